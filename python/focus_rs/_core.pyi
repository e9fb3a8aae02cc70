"""Type stubs for the private Rust extension `focus_rs._core`."""

__version__: str
