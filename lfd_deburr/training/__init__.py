"""Training: force/scan alignment, fitting, model artifacts (datasets: :mod:`lfd_deburr.datasets`).

    from lfd_deburr.training import read_dataset, train, TrainConfig
    artifact = train(["data/samples/ramp-450", "data/samples/straight-450"], TrainConfig())

Every module is loaded on first use, so importing this package stays light and free of
cycles: reading a dataset (:mod:`lfd_deburr.datasets`, e.g. in the service's
validating subprocess) does not load scikit-learn.
"""

_LAZY = {
    "ARTIFACT_FORMAT": "artifact",
    "CompensationModel": "artifact",
    "ModelArtifact": "artifact",
    "build_artifact": "artifact",
    "read_artifact": "artifact",
    "Dataset": "lfd_deburr.datasets",
    "read_dataset": "lfd_deburr.datasets",
    "safe_extract_zip": "lfd_deburr.datasets",
    "read_manifest": "lfd_deburr.datasets",
    "DATASET_FORMAT": "lfd_deburr.datasets",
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

        where = _LAZY[name]  # a training module, or the full name of another package
        module = importlib.import_module(where if "." in where else f"lfd_deburr.training.{where}")
        return getattr(module, name)
    raise AttributeError(f"module 'lfd_deburr.training' has no attribute {name!r}")
