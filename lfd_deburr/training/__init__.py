"""Training: force/scan alignment, fitting (datasets: :mod:`lfd_deburr.datasets`).

    from lfd_deburr.training import read_dataset, train, TrainConfig
    artifact = train(["data/samples/ramp-450", "data/samples/straight-450"], TrainConfig())

The model artifact that :func:`train` returns is :mod:`lfd_deburr.control.artifact`: the
control layer loads it, so it lives there and training imports it (never the other way).
Importing this package stays light: reading a dataset (e.g. in the service's validating
subprocess) loads neither scikit-learn nor SciPy; fitting imports them when it runs.
"""

# the dataset names are re-exported for ``from lfd_deburr.training import read_dataset``
from lfd_deburr.datasets import (
    DATASET_FORMAT,
    Dataset,
    read_dataset,
    read_manifest,
    safe_extract_zip,
)
from lfd_deburr.training.alignment import align_dataset, pool_pairs
from lfd_deburr.training.fitting import TrainConfig, replay_rmse, train

__all__ = [
    "Dataset",
    "read_dataset",
    "safe_extract_zip",
    "read_manifest",
    "DATASET_FORMAT",
    "align_dataset",
    "pool_pairs",
    "TrainConfig",
    "train",
    "replay_rmse",
]
