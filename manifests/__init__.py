"""dcorr.manifests: the dataset format — folder layout, sample codec, manifest schema, reading —
plus verify, stats, select and compaction over it."""
from .codec import decode_sample, encode_sample, make_row, table
from .layout import DatasetError, Layout
from .reader import Dataset, open_dataset
from .schema import MANIFEST_SCHEMA, SCHEMA_VERSION, dcorr_version

__all__ = ["MANIFEST_SCHEMA", "SCHEMA_VERSION", "Dataset", "DatasetError", "Layout", "dcorr_version", "decode_sample",
           "encode_sample", "make_row", "open_dataset", "table"]
