"""Training: dataset schemas and loaders, force/scan alignment, fitting, model artifacts."""

from lfd_deburr.training.artifact import (
    ARTIFACT_FORMAT, CompensationModel, ModelArtifact, build_artifact, read_artifact)

__all__ = ["ARTIFACT_FORMAT", "CompensationModel", "ModelArtifact", "build_artifact",
           "read_artifact"]
