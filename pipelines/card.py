"""`dcorr card DIR`: the dataset card, DIR/README.md, as the Hugging Face Hub reads it, plus
DIR/card.png (outlier-ratio histograms). Everything comes from dataset.json and the manifests;
re-running it on the same dataset gives the same bytes.

The YAML header declares the configs (one split, `train`, over the committed shards), the size
category, the license the user gives, and the features: every sample member with its type, as the
union over all samples. Declaring them is what lets `datasets.load_dataset` read a dataset that
mixes GT and no-GT sources in any shard order: without it the webdataset builder infers the
columns from the first five samples of the first tar, and a no-GT tar first has no `gt_*` columns
(DatasetGenerationError later). dcorr keeps absent GT absent in the samples (no NaN arrays): a
declared feature reads as None there; `__key__` and `__url__` are declared too, so rows keep the pair
key that joins them to the manifests (read with the parquet builder: `datasets` takes one builder
per repository, so they cannot be a second config of the webdataset one). Pushing to the Hub is the
printed `hf upload`, which sends the public files only (layout.PUBLIC). README.md and card.png are
replaced only when dcorr wrote them (CARD_MARK, the PNG's Software text).
"""
from __future__ import annotations

import io
import json

from dcorr.manifests.errors import DcorrError
from dcorr.manifests.layout import CARD, CARD_MARK, CARD_PLOT, MANIFESTS, PRIVATE, PUBLIC, SHARDS, Layout
from dcorr.manifests.reader import Dataset, iter_tar, open_shard

SIZES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
         (10_000_000, "1M<n<10M"))
LIST_MAX = 64  # shards listed one by one in data_files; more: the shards/*.tar glob


def size_category(n: int) -> str:
    return next((c for lim, c in SIZES if n < lim), "n>10M")


def features_yaml(ds: Dataset) -> list:
    """The Hub's YAML feature list: the union of every sample's members, typed by `datasets`."""
    try:
        import datasets
    except ImportError:
        raise DcorrError("dcorr card writes the features as Hugging Face `datasets` reads them: pip install "
                         "'dcorr[hub]' (or pip install datasets)") from None
    import pyarrow as pa

    from datasets.features.features import cast_to_python_objects

    from dcorr.manifests.codec import decode_sample

    schemas = []
    for url in ds.shards():
        rows = []
        with open_shard(url) as f:
            for raw in iter_tar(f, url):
                s = decode_sample(raw)
                rows.append({f"{k}.npy": v for k, v in s.items() if not k.startswith("__") and k != "meta"}
                            | {"meta.json": s["meta"]})
        schemas.append(pa.Table.from_pylist(cast_to_python_objects(rows, only_1d_for_numpy=True)).schema)
    schema = pa.unify_schemas(schemas, promote_options="permissive") if schemas else pa.schema([])
    order = sorted(schema.names)
    keys = [pa.field("__key__", pa.string()), pa.field("__url__", pa.string())]  # what joins rows to manifests
    feats = datasets.Features.from_arrow_schema(pa.schema(keys + [schema.field(n) for n in order]))
    return feats._to_yaml_list()


def _yaml(doc) -> str:
    import yaml

    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True, width=120)


def _stats_md(rep: dict) -> str:
    from .render import HEADERS, _row

    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    for g in [*rep["groups"], {**rep["overall"], "key": {"": "overall"}}]:
        lines.append("| " + " | ".join(c.replace("|", "/") for c in _row(g)) + " |")
    return "\n".join(lines)


def _parts(doc: dict) -> list[dict]:
    cfg = doc.get("config") or {}
    return cfg.get("mixture") or [cfg]


def _provenance(ds: Dataset) -> str:
    doc = ds.doc
    t = ds.manifests(["source", "source_kind", "matcher", "filter", "domain", "status"]).to_pylist()
    srcs = sorted({(r["source_kind"], r["source"]) for r in t})
    lines = [f"- dcorr {doc.get('dcorr_version')}, manifest schema {doc.get('schema_version')}, build seed "
             f"{doc.get('seed')}, complete: {doc.get('complete')}",
             f"- matchers: {', '.join(sorted({r['matcher'] for r in t}))}; filters: "
             f"{', '.join(sorted({r['filter'] for r in t}))}; domains: "
             f"{', '.join(sorted({r['domain'] or '-' for r in t}))}"]
    for p in _parts(doc):
        u = p.get("unit") or {}
        lines.append(f"- part {', '.join(p.get('sources') or [])}: matcher {u.get('matcher', {}).get('name')}, filter "
                     f"{u.get('filter', {}).get('name')}, pairs {(p.get('pairs') or {}).get('mode')}, weight "
                     f"{p.get('weight', 1)}")
    lines.append(f"- {len(srcs)} source(s): " + ", ".join(f"{k}:{s}" for k, s in srcs[:20]) +
                 (" …" if len(srcs) > 20 else ""))
    return "\n".join(lines)


PLOT_MARK = "dcorr card"  # the PNG's Software text: a card.png dcorr wrote


def upload_command(root: str, repo: str = "USER/NAME") -> str:
    """The `hf upload` that publishes the dataset's public files only (layout.PUBLIC, hidden ones out)."""
    inc = " ".join(f"--include '{p}'" for p in PUBLIC)
    exc = " ".join(f"--exclude '{p}'" for p in PRIVATE)
    return f"hf upload {repo} {root} . --repo-type dataset {inc} {exc}"


def _check_own_card(lay: Layout) -> None:
    """Replace README.md / card.png only when dcorr wrote them (its marks); a user's own is kept."""
    for name, mark in ((CARD, CARD_MARK.encode()), (CARD_PLOT, PLOT_MARK.encode())):
        if lay.store.exists(name) and mark not in lay.store.read_bytes(name, limit=64 << 20):
            raise DcorrError(f"{lay.store.path(name)} exists and was not written by dcorr card: move it aside (or "
                             "merge it into the card afterwards); dcorr does not replace a file it did not write")


def _check_no_stray_shards(lay: Layout, committed: list[str]) -> None:
    """The upload's `shards/*.tar` would also send a tar no manifest commits (a killed build's): refused."""
    stray = sorted(set(lay.shard_files_on_storage()) - set(committed))
    if stray:
        raise DcorrError(f"{lay.store.path(SHARDS)} holds {len(stray)} uncommitted tar(s) (e.g. {stray[0]}) that the "
                         "upload's pattern would send: re-run the build that wrote the dataset (a resume removes them) "
                         "or delete them")


def card(root: str, license: str = "other", pretty_name: str | None = None) -> dict:
    """Write DIR/README.md and DIR/card.png; returns {'readme', 'plot', 'pairs', 'upload'}."""
    from dcorr.manifests import stats as st

    from .render import stats_figure

    ds = Dataset(root)
    lay = Layout(root)
    if not ds.complete:
        raise DcorrError(f"{root}: the build is not finished (dataset.json complete: false): finish it first")
    names = ds.shard_names()
    if not names:
        raise DcorrError(f"{root}: no ok pairs (no shards): there is nothing to publish (dcorr stats {root} says why)")
    _check_own_card(lay)
    _check_no_stray_shards(lay, names)
    tab = st.load([root])
    rep = st.compute(tab, ["matcher", "domain"])
    n_ok = rep["overall"]["pairs_ok"]
    files = [f"{SHARDS}/{n}" for n in names] if len(names) <= LIST_MAX else [f"{SHARDS}/*.tar"]
    header = {"license": license, "pretty_name": pretty_name or f"dcorr correspondences ({lay.url.rsplit('/', 1)[-1]})",
              "size_categories": [size_category(n_ok)], "tags": ["two-view-geometry", "correspondences", "dcorr",
                                                                  "webdataset"],
              # one config: `datasets` picks one builder for a whole repository from its first config's files
              # (load.py infer_module_for_data_files), so a Parquet "manifests" config beside the webdataset one
              # would be read as tars; the manifests load with the parquet builder instead (below)
              "configs": [{"config_name": "default", "data_files": [{"split": "train", "path": files}]}],
              "dataset_info": {"features": features_yaml(ds)}}
    buf = io.BytesIO()
    stats_figure(tab).savefig(buf, format="png", dpi=110, metadata={"Software": PLOT_MARK})
    lay.store.write_bytes(CARD_PLOT, buf.getvalue())
    body = (f"---\n{_yaml(header)}---\n\n# {header['pretty_name']}\n\n"
            f"Two-view putative correspondences built with dcorr: {n_ok} pairs in {len(names)} WebDataset shards, one "
            "sample per pair (`corr.npy` x1 y1 x2 y2 in pixels, `kept.npy` the filter's decision, `score.npy`, the GT "
            "errors `gt_err.npy` / `gt_reproj.npy` / `gt_px.npy` where the geometry is known, `meta.json`). Members "
            "absent from a sample (no GT) read as None.\n\n"
            "Each row's `__key__` is the pair key of its manifest row: the manifests (one row per attempted pair, ok "
            "or skipped, with counts, outlier ratios and status) join on it.\n\n"
            "```python\nimport datasets\nds = datasets.load_dataset(\"PATH_OR_REPO\", split=\"train\")\n"
            f"man = datasets.load_dataset(\"parquet\", data_files=\"PATH/{MANIFESTS}/*.parquet\", split=\"train\")"
            f"  # pair_key = __key__\n# on the Hub: data_files=\"hf://datasets/REPO/{MANIFESTS}/*.parquet\"\n```\n\n"
            f"Publish the public files only:\n\n```bash\n{upload_command('.')}\n```\n\n"
            f"## Statistics\n\n{_stats_md(rep)}\n\n![outlier ratios]({CARD_PLOT})\n\n"
            f"## Provenance\n\n{_provenance(ds)}\n\nStatistics JSON (`dcorr stats --json`):\n\n```json\n"
            f"{json.dumps(st.rounded(rep)['overall'], indent=1, sort_keys=True)}\n```\n\n{CARD_MARK}\n")
    lay.store.write_bytes(CARD, body.encode())
    return {"readme": lay.store.path(CARD), "plot": lay.store.path(CARD_PLOT), "pairs": n_ok,
            "upload": upload_command(root)}
