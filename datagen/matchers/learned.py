"""kornia's learned matchers: LightGlue on DISK / ALIKED features, LighterGlue on XFeat, and LoFTR.

The low-outlier putative sets of the paper's ablation. Same contract as SIFT: `features(frame)` once per
frame (LoFTR: its backbone maps, via `LoFTR.extract_features`), `match(fa, fb)` per pair, plus
`match_batch(pairs)` which on CUDA runs pairs of equal shape in one forward pass.

Images are resized so the long side is at most `max_side` (LightGlue family 1024, LoFTR 640, whose
memory grows with the square of the side; LoFTR sides are also cut to multiples of 8). Keypoints come
back in original-image pixels (pixel-centre convention). Weights load from local files only
(`dcorr.datagen.weights`); models are built with kornia's classes and no pretrained download.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dcorr.manifests.errors import DcorrError

from .. import weights as W
from .base import cap

_MODELS: dict[tuple, object] = {}  # one model set per process and config: units reuse it


def pick_device(name: str):
    from dcorr.model.runtime import follow_omp_threads, pick_device as pick

    follow_omp_threads()  # build workers: one thread each, one process per core
    return pick(name)


def _load(path) -> dict:
    import pickle
    import warnings

    import torch

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError, AttributeError, TypeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise DcorrError(f"refusing to load {path}: not a plain tensor checkpoint ({first})") from None
    if not isinstance(sd, dict):
        raise DcorrError(f"{path}: not a state dict")
    return sd


def image_tensor(frame, max_side: int, multiple: int = 1, gray: bool = False, device=None, upscale: bool = False):
    """Frame → (1, C, H, W) float32 in [0, 1] at ≤ max_side (= max_side when upscale: the authors'
    extractor resize), and (sx, sy): tensor px per original px."""
    import torch

    img = frame.image
    if gray and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if not gray and img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    h, w = img.shape[:2]
    s = max_side / max(h, w) if upscale else min(1.0, max_side / max(h, w))
    tw, th = max(multiple, int(round(w * s)) // multiple * multiple), max(multiple,
                                                                          int(round(h * s)) // multiple * multiple)
    if (tw, th) != (w, h):
        img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    t = torch.from_numpy(np.ascontiguousarray(img)).float().div_(255.0)
    t = t[None, None] if gray else t.permute(2, 0, 1)[None]
    ow, oh = frame.orig_size
    return t.to(device), (tw / ow, th / oh)


def to_original(p, s) -> np.ndarray:
    """Tensor-pixel coordinates (n, 2) → original-image pixels (pixel-centre convention)."""
    p = p.detach().float().cpu().numpy()
    return ((p + 0.5) / np.asarray(s, np.float32) - 0.5).astype(np.float32)


def batches(keys: list, batched: bool, size: int):
    """Index chunks of at most `size` pairs sharing a shape key (batched), or one pair each."""
    groups: dict = {}
    for k, key in enumerate(keys):
        if key is not None:  # None: nothing to match
            groups.setdefault(key if batched else k, []).append(k)
    size = max(1, size)
    for idx in groups.values():
        yield from (idx[i:i + size] for i in range(0, len(idx), size))


class _Batched:
    """match() is match_batch() of one pair; CUDA batches pairs of equal shape (on CPU one process
    per core with one pair at a time is the faster layout)."""

    def match(self, fa, fb):
        return self.match_batch([(fa, fb)])[0]

    def batched(self) -> bool:
        return self.device.type == "cuda"


@dataclass
class KeypointFeatures:
    kpts: object  # (n, 2) torch, tensor pixels
    desc: object  # (n, D) torch
    size: tuple[int, int]  # (w, h) tensor pixels
    s: tuple[float, float]  # tensor px per original px


# --- LightGlue family -------------------------------------------------------------------------------

def half(conf, device) -> bool:
    """Half precision: only on CUDA and only under --matcher-precision auto (the authors run fp32)."""
    return device.type == "cuda" and conf.matcher_precision == "auto"


def _lightglue(features: str, path, device, mp: bool = False):
    import torch
    from kornia.feature import LightGlue

    arch = {k: v for k, v in LightGlue.features[features].items() if k != "weights"}
    model = LightGlue(features=None, flash=device.type == "cuda", mp=mp, **arch)
    sd = lightglue_state(_load(path), model.conf.n_layers)
    own = model.state_dict()
    learned = {n for n, _ in model.named_parameters()}
    missing = sorted(k for k in learned if k not in sd)
    shapes = sorted(f"{k} {tuple(sd[k].shape)} (LightGlue '{features}': {tuple(own[k].shape)})" for k in own
                    if k in sd and tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or shapes:
        what = "; ".join(x for x in (f"missing {', '.join(missing[:4])}{' …' if len(missing) > 4 else ''}"
                                     if missing else "", f"shape mismatch {', '.join(shapes[:3])}" if shapes else "")
                         if x)
        raise DcorrError(f"{path}: does not fit LightGlue '{features}' ({what}); GIM's released LightGlue is trained "
                         "on SuperPoint descriptors (256-d), which kornia has no extractor for")
    model.load_state_dict({k: v for k, v in sd.items() if k in own}, strict=False)
    return model.eval().to(device), torch


def lightglue_state(sd: dict, n_layers: int) -> dict:
    """A LightGlue state dict in any published layout → kornia's names. Handled: a Lightning /
    GIM `state_dict` wrapper; GIM's `model.` (the matcher) and `superpoint.` (its detector, dropped)
    prefixes (GIM demo.py); LighterGlue's `matcher.` prefix; the original cvg/LightGlue release's
    `self_attn.{i}` / `cross_attn.{i}` (kornia and glue-factory: `transformers.{i}.self_attn`)."""
    if isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if any(k.startswith("model.") for k in sd):
        sd = {k.removeprefix("model."): v for k, v in sd.items() if not k.startswith("superpoint.")}
    sd = {k.removeprefix("matcher."): v for k, v in sd.items()}
    for i in range(n_layers):
        sd = {k.replace(f"self_attn.{i}.", f"transformers.{i}.self_attn.")
              .replace(f"cross_attn.{i}.", f"transformers.{i}.cross_attn."): v for k, v in sd.items()}
    return sd


def _extractor(kind: str, path, n: int, device, threshold: float = 0.0):
    from kornia.feature import ALIKED, DISK, XFeat

    if kind == "disk":
        m = DISK()
        m.load_state_dict(_load(path)["extractor"])
    elif kind == "aliked":  # top-k mode (threshold 0), or the authors' threshold mode (every keypoint above it)
        m = ALIKED(model_name="aliked-n16", max_num_keypoints=-1 if threshold > 0 else n, detection_threshold=threshold)
        m.load_state_dict(_load(path))
    else:
        m = XFeat(top_k=n)
        m.net.load_state_dict(_load(path))
    return m.eval().to(device)


class LightGlueMatcher(_Batched):
    """kind: 'disk' | 'aliked' | 'xfeat' (XFeat + LighterGlue)."""

    def __init__(self, conf, runtime, kind: str, name: str):
        self.conf, self.kind, self.name, self.batch = conf, kind, name, runtime.batch
        self.device = pick_device(runtime.device)
        self.max_side = conf.max_side or 1024
        mp = half(conf, self.device)
        key = (name, conf.weights, str(self.device), conf.n_features, conf.detection_threshold, mp)
        if key not in _MODELS:
            ext_path, lg_path = W.resolve(name, conf.weights)
            _MODELS[key] = (_extractor(kind, ext_path, conf.n_features, self.device, conf.detection_threshold),
                            _lightglue(kind, lg_path, self.device, mp)[0])
        self.extractor, self.lightglue = _MODELS[key]

    def features(self, frame) -> KeypointFeatures:
        import torch

        img, s = image_tensor(frame, self.max_side, device=self.device, upscale=self.conf.matcher_upscale)
        with torch.inference_mode():
            if self.kind == "disk":
                f = self.extractor(img, n=self.conf.n_features, pad_if_not_divisible=True)[0]
                kp, desc = f.keypoints, f.descriptors
            elif self.kind == "aliked":
                f = self.extractor(img)[0]
                kp, desc = f.keypoints, f.descriptors
            else:
                f = self.extractor.detectAndCompute(img, top_k=self.conf.n_features)[0]
                kp, desc = f["keypoints"], f["descriptors"]
        return KeypointFeatures(kp.float(), desc.float(), (img.shape[3], img.shape[2]), s)

    def match_batch(self, pairs):
        """Pairs with equal keypoint counts share one LightGlue forward on CUDA."""
        import torch

        empty = (np.zeros((0, 4), np.float32), np.zeros((0,), np.float32))
        out: list = [empty] * len(pairs)
        keys = [(len(fa.kpts), len(fb.kpts)) if min(len(fa.kpts), len(fb.kpts)) >= 2 else None for fa, fb in pairs]
        for chunk in batches(keys, self.batched(), self.batch):
            data = {}
            for side in (0, 1):
                fs = [pairs[k][side] for k in chunk]
                data[f"image{side}"] = {
                    "keypoints": torch.stack([f.kpts for f in fs]), "descriptors": torch.stack([f.desc for f in fs]),
                    "image_size": torch.tensor([f.size for f in fs], dtype=torch.float32, device=self.device)}
            with torch.inference_mode():
                res = self.lightglue(data)
            for b, k in enumerate(chunk):
                fa, fb = pairs[k]
                m, sc = res["matches"][b], res["scores"][b]
                corr = np.concatenate([to_original(fa.kpts[m[:, 0]], fa.s), to_original(fb.kpts[m[:, 1]], fb.s)], 1)
                out[k] = cap(corr, sc.float().cpu().numpy().astype(np.float32), self.conf.num_corr)
        return out


# --- LoFTR ------------------------------------------------------------------------------------------

class LoFTRMatcher(_Batched):
    """Detector-free: per-frame 'features' are LoFTR's backbone maps (coarse + fine), computed once."""

    def __init__(self, conf, runtime, name: str, random_weights: bool = False):
        import torch
        from kornia.feature import LoFTR

        self.conf, self.name, self.batch = conf, name, runtime.batch
        self.device = pick_device(runtime.device)
        self.max_side = conf.max_side or 640
        key = (name, conf.weights, str(self.device), random_weights)
        if key not in _MODELS:
            model = LoFTR(pretrained=None)
            if random_weights:  # plumbing tests only: the output is meaningless
                torch.manual_seed(0)
            else:
                _, path = W.resolve(name, conf.weights)
                sd = _load(path)
                model.load_state_dict(sd.get("state_dict", sd))
            _MODELS[key] = model.eval().to(self.device)
        self.model = _MODELS[key]

    def features(self, frame):
        import torch

        img, s = image_tensor(frame, self.max_side, multiple=8, gray=True, device=self.device,
                              upscale=self.conf.matcher_upscale)
        with torch.inference_mode():
            maps = self.model.extract_features(img)
        return {"maps": maps, "size": (img.shape[3], img.shape[2]), "s": s}

    def match_batch(self, pairs):
        """Pairs of equal image sizes share one LoFTR forward on CUDA (fp16 autocast)."""
        import torch

        out: list = [None] * len(pairs)
        amp = half(self.conf, self.device)
        for chunk in batches([(fa["size"], fb["size"]) for fa, fb in pairs], self.batched(), self.batch):
            data = {f"features{side}": {m: torch.cat([pairs[k][side]["maps"][m] for k in chunk])
                                        for m in ("coarse", "fine")} for side in (0, 1)}
            with torch.inference_mode(), torch.autocast(self.device.type, dtype=torch.float16, enabled=amp):
                res = self.model(data)
            bi = res["batch_indexes"]
            for b, k in enumerate(chunk):
                sel = bi == b
                fa, fb = pairs[k]
                corr = np.concatenate([to_original(res["keypoints0"][sel], fa["s"]),
                                       to_original(res["keypoints1"][sel], fb["s"])], 1)
                out[k] = cap(corr, res["confidence"][sel].float().cpu().numpy(), self.conf.num_corr)
        return out
