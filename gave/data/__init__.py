"""RGB-D pair datasets: readers of ScanNet, 3DMatch (and 7-Scenes in its layout) and TUM
RGB-D, the embedded synthetic dataset, and `build_dataset`, the one entry point that
training and evaluation use."""

from .cache import InMemory
from .io import DataError, Frame
from .pairs import DEFAULT_SIZE, DEFAULT_SPACING, FramePairs
from .readers import scannet, threedmatch, tum
from .synthetic import SyntheticPairs

DATASETS = ("synthetic", "scannet", "3dmatch", "tum")
SHARED_7SCENES = "../shared/data/7scenes-redkitchen"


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


def build_dataset(name="synthetic", root=None, split="train", size=DEFAULT_SIZE, spacing=DEFAULT_SPACING,
                  frames="0:1", scenes=64, pairs_per_scene=8, seed=0, K=None):
    """A torch Dataset of RGB-D pairs (items as gave.data.pairs.make_item returns)."""
    if name == "synthetic":
        return SyntheticPairs(scenes, pairs_per_scene, size, seed, split)
    if name not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {name!r}")
    if root is None:
        raise ValueError(f"dataset {name!r} needs a root folder")
    start, stop = parse_range(frames)
    if name == "scannet":
        seqs = scannet(root, split)
    elif name == "3dmatch":
        seqs = threedmatch(root)
    else:
        seqs = tum(root, K)
    return FramePairs(frame_range(seqs, start, stop), spacing, size, source=f"{name} at {root}")


__all__ = ["DATASETS", "DataError", "Frame", "FramePairs", "InMemory", "SHARED_7SCENES", "SyntheticPairs", "build_dataset",
           "frame_range", "scannet", "threedmatch", "tum"]
