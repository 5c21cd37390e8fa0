"""How far the camera moves between the two views of a training config's pairs, from the
ground-truth poses alone (no image is read): python -m gave.motion --config FILE

One row per data set of the config (its sources, or its data, and its held-out sets): the
rotation between the views (mean and max, degrees), the translation (mean and max, cm) and
the pairs. configs/gave_real.toml's spacings were chosen, and its comment written, with it."""

import argparse

import numpy as np
import torch

from .config import ConfigError, config_from, read_file
from .data import FramePairs, build_dataset
from .errors import add_debug_flag, reported
from .metrics import rotation_error, translation_error


def motion(pairs):
    """(rotation errors of the identity in degrees, translations in cm) of a FramePairs' pairs."""
    rel = torch.tensor(np.stack([np.linalg.inv(f1.pose) @ f0.pose for f0, f1 in pairs.pairs]))
    eye = torch.eye(3, dtype=rel.dtype).expand(len(rel), 3, 3)
    return rotation_error(rel[:, :3, :3], eye), translation_error(rel[:, :3, 3], torch.zeros_like(rel[:, :3, 3]))


def table(config):
    """Markdown rows of each recorded data set of `config` (a TrainConfig)."""
    sets = [("training", data) for data in config.sources or [config.data]]
    sets += [(f"held out {name}", data) for name, data in config.heldout.items()]
    lines = ["| set | root | frames | spacing | rotation mean / max (°) | translation mean / max (cm) | pairs |",
             "|---|---|---|---|---|---|---|"]
    for what, data in sets:
        pairs = build_dataset(data, seed=config.seed)
        if not isinstance(pairs, FramePairs):
            continue  # synthetic pairs have no recorded poses to measure
        rot, trans = motion(pairs)
        lines.append(f"| {what} | {data.root} | {data.frames} | {data.spacing} | {rot.mean():.1f} / {rot.max():.1f} | "
                     f"{trans.mean():.1f} / {trans.max():.1f} | {len(pairs)} |")
    return "\n".join(lines)


@reported("python -m gave.motion")
def main(argv=None):
    parser = add_debug_flag(argparse.ArgumentParser(prog="python -m gave.motion", description=__doc__.split("\n\n")[0]))
    parser.add_argument("--config", required=True, help="a gave.train config file (YAML or TOML)")
    args = parser.parse_args(argv)
    try:
        config = config_from({"file": read_file(args.config), "source": args.config, "flags": {}})
    except ConfigError as e:
        parser.error(str(e))
    print(table(config))


if __name__ == "__main__":
    main()
