"""Offline datasets: `TransitionDataset`, the builders (random / medium / medium-replay / mixed-X),
storage as local Minari datasets or D4RL-style `.npz` / `.hdf5` files, and density plots.

Needs the `rl` extra (gymnasium, minari, h5py; torch for the SAC-based kinds).
"""

from focus_rs.data.builders import (
    BASE_KINDS,
    MediumSource,
    MediumSourceConfig,
    make_dataset,
    medium_source,
    mix_datasets,
    parse_kind,
)
from focus_rs.data.dataset import (
    ARRAY_KEYS,
    METADATA_KEYS,
    DatasetValidationError,
    TransitionDataset,
    concatenate,
    dataset_fingerprint,
)
from focus_rs.data.plotting import plot_density
from focus_rs.data.storage import (
    dataset_id_for,
    dataset_writer,
    datasets_root,
    list_datasets,
    load_dataset,
    save_dataset,
    save_hdf5,
    save_minari,
    save_npz,
    validate_dataset_id,
)


def normalized_score(returns, references):  # noqa: ANN001, ANN201 - thin re-export
    """100 * (R - random) / (expert - random) for `references = (random, expert)`."""
    from focus_rs.utils.gym_helpers import normalized_score as _score

    if references is None:
        raise ValueError("references must be (random_return, expert_return)")
    return _score(returns, references)


__all__ = [
    "ARRAY_KEYS",
    "BASE_KINDS",
    "METADATA_KEYS",
    "DatasetValidationError",
    "MediumSource",
    "MediumSourceConfig",
    "TransitionDataset",
    "concatenate",
    "dataset_fingerprint",
    "dataset_id_for",
    "dataset_writer",
    "datasets_root",
    "list_datasets",
    "load_dataset",
    "make_dataset",
    "medium_source",
    "mix_datasets",
    "normalized_score",
    "parse_kind",
    "plot_density",
    "save_dataset",
    "save_hdf5",
    "save_minari",
    "save_npz",
    "validate_dataset_id",
]
