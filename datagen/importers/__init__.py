"""Importers: common layouts → the `dcorr-posed/1` JSON (see sources/posed.py) or straight to a
dataset. One module each:
  layouts    TUM RGB-D, ScanNet exports, calibrated stereo rigs, rectified disparity pairs
  colmap     COLMAP models (covisibility pairs) and pycolmap SfM runs
  megadepth  MegaDepth scenes: undistorted SfM + h5 depth maps, overlap pairs
  mvimgnet   MVImgNet objects (COLMAP model per object) → one posed JSON each
  arkit      ARKit RGB-D captures in the ARKitScenes layout (.traj poses, .pincam K, mm depth)
  hdf5       OANet / CLNet HDF5 dumps → dcorr shards + manifests
  pairs      SuperGlue / LoFTR pair lists (ScanNet-1500, YFCC) and MegaDepth-1500 scene-info .npz
A malformed input is an ImporterError: one line naming the file and what is wrong."""
from .common import ImporterError
from .arkit import arkit_to_posed
from .colmap import colmap_to_posed, run_sfm, video_frames
from .hdf5 import hdf5_to_dataset
from .layouts import disparity_pair_to_posed, scannet_to_posed, stereo_rig_to_posed, tum_to_posed
from .megadepth import megadepth_to_posed
from .mvimgnet import mvimgnet_to_posed
from .pairs import megadepth_npz_to_posed, pairs_to_posed



def run(fn, *args) -> dict:
    """Call an importer; a file it cannot read becomes an ImporterError naming the file (one line)."""
    try:
        return fn(*args)
    except OSError as e:
        raise ImporterError(f"{e.filename or args[0]}: {e.strerror or e}") from None


__all__ = ["run", "ImporterError", "arkit_to_posed", "colmap_to_posed", "disparity_pair_to_posed", "hdf5_to_dataset",
           "megadepth_npz_to_posed", "megadepth_to_posed", "mvimgnet_to_posed", "pairs_to_posed", "run_sfm",
           "scannet_to_posed", "stereo_rig_to_posed", "tum_to_posed", "video_frames"]
