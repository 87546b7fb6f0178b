"""Training: dataset schemas and loaders, force/scan alignment, fitting, model artifacts.

    from lfd_deburr.training import read_dataset, train, TrainConfig
    artifact = train(["data/samples/ramp-450", "data/samples/straight-450"], TrainConfig())

Every module is loaded on first use, so importing this package stays light and free of
cycles: reading a dataset (:mod:`~lfd_deburr.training.datasets`, e.g. in the service's
validating subprocess) does not load scikit-learn.
"""

_LAZY = {
    "ARTIFACT_FORMAT": "artifact",
    "CompensationModel": "artifact",
    "ModelArtifact": "artifact",
    "build_artifact": "artifact",
    "read_artifact": "artifact",
    "Dataset": "datasets",
    "read_dataset": "datasets",
    "safe_extract_zip": "datasets",
    "read_manifest": "datasets",
    "DATASET_FORMAT": "datasets",
    "align_dataset": "alignment",
    "pool_pairs": "alignment",
    "TrainConfig": "fitting",
    "train": "fitting",
    "replay_rmse": "fitting",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f"lfd_deburr.training.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'lfd_deburr.training' has no attribute {name!r}")
