"""RGB-D pair datasets: readers of ScanNet, 3DMatch (and 7-Scenes in its layout) and TUM
RGB-D, the embedded synthetic dataset, and `build_dataset`, the one entry point that
training and evaluation use."""

from .cache import InMemory, loader_workers
from .io import DataError, Frame
from .pairs import DEFAULT_SIZE, DEFAULT_SPACING, FramePairs
from .readers import scannet, threedmatch, tum
from .synthetic import SyntheticPairs

DATASETS = ("synthetic", "scannet", "3dmatch", "tum")


def frame_range(sequences, start=0.0, stop=1.0):
    """The frames of each sequence from fraction `start` to `stop` of its length (e.g.
    0:0.7 for training and 0.7:1 for evaluation on one recording)."""
    if not 0 <= start < stop <= 1:
        raise ValueError(f"frame range must satisfy 0 <= start < stop <= 1, got {start}:{stop}")
    return [seq[round(start * len(seq)):round(stop * len(seq))] for seq in sequences]


def parse_range(text):
    """'0:0.7' -> (0.0, 0.7)."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"frame range must look like 0:0.7, got {text!r}") from None
    return a, b


def build_dataset(data, seed=0, full_resolution=False):
    """A torch Dataset of RGB-D pairs (items as gave.data.pairs.make_item returns) of the
    pairs a gave.config.DataConfig names; seed: the synthetic scenes'. full_resolution:
    recorded frames' items also hold the pair at its own resolution (FramePairs)."""
    if data.dataset == "synthetic":
        if full_resolution:
            raise ValueError("the synthetic pairs exist at the evaluation size only: no full resolution")
        return SyntheticPairs(data.scenes, data.pairs_per_scene, data.size, seed, data.split)
    if data.dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {data.dataset!r}")
    if data.root is None:
        raise ValueError(f"dataset {data.dataset!r} needs a root folder (--root)")
    start, stop = parse_range(data.frames)
    if data.dataset == "scannet":
        seqs = scannet(data.root, data.split)
    elif data.dataset == "3dmatch":
        seqs = threedmatch(data.root)
    else:
        K = None
        if data.intrinsics:
            from ..config import parse_intrinsics

            fx, fy, cx, cy = parse_intrinsics(data.intrinsics)
            K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        seqs = tum(data.root, K)
    return FramePairs(frame_range(seqs, start, stop), data.spacing, data.size, source=f"{data.dataset} at {data.root}",
                      skip_invalid=data.skip_invalid, full_resolution=full_resolution)


__all__ = ["DATASETS", "DataError", "Frame", "FramePairs", "InMemory", "SyntheticPairs", "build_dataset",
           "frame_range", "loader_workers", "scannet", "threedmatch", "tum"]
