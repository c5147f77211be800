"""dcorr.model: correspondence encoders (CorrFormer, CLNet), CorrMAE pre-training, the iterative
pruner, losses and the field's metrics. Pure PyTorch (+ OpenCV for pose recovery in metrics); reads
data only through the dataset format (`dcorr.manifests`), never the data engine's internals.

Tensor layout follows the peers: features are (B, C, N, 1) so 1×1 Conv2d acts per correspondence;
correspondences are (B, N, 4) normalised coordinates [x1, y1, x2, y2].
"""
from .checkpoint import load_pruner
from .corrmae import CorrMAE, CorrMAEConf
from .encoders import ENCODERS
from .pruner import Pruner, PrunerConf
from .runtime import pick_device

__all__ = ["ENCODERS", "CorrMAE", "CorrMAEConf", "Pruner", "PrunerConf", "load_pruner", "pick_device"]
