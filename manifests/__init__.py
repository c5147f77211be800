"""dcorr.manifests: the Parquet manifest schema, reading datasets, verification."""
from .schema import MANIFEST_SCHEMA, SCHEMA_VERSION, dcorr_version

__all__ = ["MANIFEST_SCHEMA", "SCHEMA_VERSION", "dcorr_version"]
