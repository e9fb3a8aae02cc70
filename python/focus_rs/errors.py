"""The focus-rs exception hierarchy (defined in the Rust core, re-exported here).

- `FocusError(Exception)`: base of everything focus-rs raises on purpose.
- `InvalidInputError(FocusError, ValueError)`: bad data (shape, dtype, NaN/inf, too few rows).
- `InvalidOptionError(FocusError, ValueError)`: an option value outside its domain.
- `TooLargeError(FocusError, MemoryError)`: the computation would not fit in memory; lower
  `max_samples`.
- `NumericalError(FocusError, ArithmeticError)`: a factorisation or optimisation failed.

An interrupted sweep (Ctrl-C) raises the builtin `KeyboardInterrupt`; wrong argument types raise
the builtin `TypeError`.
"""

from focus_rs._core import (
    FocusError,
    InvalidInputError,
    InvalidOptionError,
    NumericalError,
    TooLargeError,
)

__all__ = ["FocusError", "InvalidInputError", "InvalidOptionError", "NumericalError", "TooLargeError"]
