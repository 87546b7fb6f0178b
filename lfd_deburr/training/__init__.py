"""Training: dataset schemas and loaders, force/scan alignment, fitting, model artifacts.

    from lfd_deburr.training import read_dataset, train, TrainConfig
    artifact = train(["data/samples/ramp-450", "data/samples/straight-450"], TrainConfig())

Only the artifact module is imported eagerly (the control package imports it); the rest is
loaded on first use, so importing this package stays light and free of cycles.
"""

from lfd_deburr.training.artifact import (
    ARTIFACT_FORMAT, CompensationModel, ModelArtifact, build_artifact, read_artifact)

_LAZY = {
    "Dataset": "datasets", "read_dataset": "datasets", "safe_extract_zip": "datasets",
    "read_manifest": "datasets", "DATASET_FORMAT": "datasets",
    "align_dataset": "alignment", "pool_pairs": "alignment",
    "TrainConfig": "fitting", "train": "fitting", "replay_rmse": "fitting",
}

__all__ = ["ARTIFACT_FORMAT", "CompensationModel", "ModelArtifact", "build_artifact",
           "read_artifact", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f"lfd_deburr.training.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'lfd_deburr.training' has no attribute {name!r}")
