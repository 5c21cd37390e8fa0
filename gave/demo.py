"""The main job: python -m gave.demo

A short unsupervised GAVE training on the embedded synthetic dataset, then evaluation on
held-out synthetic scenes against the identity pose, SIFT + RANSAC and (where open3d is
installed) Open3D's RGB-D odometry and FPFH + RANSAC, each also refined by ICP, as is the
trained GAVE (the row "GAVE + ICP": gave.register's method gave+icp with this checkpoint),
ending with the metric tables and where the checkpoint, logs and tables went. Defaults take a few
minutes on a 2-core CPU; on a GPU raise --steps and --size."""

import argparse
import os
import sys

from . import evaluate, open3d_baselines
from .checkpoint import LAST, load_model, pick_device
from .clone import COMMITTED_GAVE_64
from .config import MAX_SIZE, DataConfig, TrainConfig, device_flag, whole_number
from .errors import add_debug_flag, reported
from .run_folder import require_writable
from .train import train

# A small GAVE trained on the real 7-Scenes frames (results/comparison-cpu-64px/README.md),
# committed in the repository: found beside a clone, not in an installed wheel.
PRETRAINED = COMMITTED_GAVE_64
PRETRAINED_ROW = "GAVE (committed, trained on 7-Scenes)"


@reported("python -m gave.demo")
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m gave.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/demo", help="checkpoint, logs and result tables go here")
    p.add_argument("--steps", type=whole_number(1), default=150)
    p.add_argument("--batch-size", type=whole_number(1), default=4)
    p.add_argument("--size", type=whole_number(16, MAX_SIZE), default=64, help="square image size (a multiple of 8)")
    p.add_argument("--scenes", type=whole_number(1), default=24, help="synthetic training scenes")
    p.add_argument("--eval-scenes", type=whole_number(1), default=12, help="held-out synthetic scenes")
    p.add_argument("--device", type=device_flag, default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--seed", type=whole_number(0), default=0)
    p.add_argument("--pretrained", default=PRETRAINED,
                   help="also evaluate this checkpoint ('' for none; default: the committed 7-Scenes GAVE of a clone)")
    p.add_argument("--overwrite", action="store_true", help="train again where --out holds an earlier demo")
    add_debug_flag(p)
    args = p.parse_args(argv)
    if args.size % 8:
        p.error(f"argument --size: must be a multiple of 8, got {args.size}")
    require_writable(args.out)  # before the training: the demo must not end in a folder it cannot write
    run = os.path.join(args.out, "train")
    if args.pretrained and not os.path.isfile(args.pretrained):
        if args.pretrained != PRETRAINED:
            p.error(f"--pretrained: no file {args.pretrained}")
        print(f"[demo] the row '{PRETRAINED_ROW}' needs a clone of the repository: {PRETRAINED} is not beside "
              f"this installation (pass --pretrained PATH to evaluate another checkpoint)", file=sys.stderr)
        args.pretrained = ""
    if args.pretrained:
        load_model(args.pretrained)  # a bad file is named before the training, not after it
    config = TrainConfig(model="gave", fusion="llt", data=DataConfig(dataset="synthetic", size=args.size,
                                                                      scenes=args.scenes, pairs_per_scene=8),
                         batch_size=args.batch_size, steps=args.steps, device=args.device, seed=args.seed, out=run,
                         log_every=10, checkpoint_every=50, overwrite=args.overwrite)
    print(f"[demo] 1/2 training GAVE (unsupervised) for {args.steps} steps on synthetic RGB-D pairs "
          f"({args.size}x{args.size}, batch {args.batch_size})", file=sys.stderr)
    try:
        train(config)
    except FileExistsError as e:
        p.error(f"{e} (the demo: --overwrite)")
    baselines, refine = ["identity", "sift"], "none"
    try:
        open3d_baselines.require()
        baselines += list(open3d_baselines.NAMES)
        refine = "icp"
    except ImportError as e:
        print(f"[demo] no Open3D rows (nor GAVE + ICP): {e}", file=sys.stderr)
    print("[demo] 2/2 evaluating on held-out synthetic scenes against the identity, SIFT + RANSAC"
          + (" and Open3D" if len(baselines) > 2 else ""), file=sys.stderr)
    results_dir = os.path.join(args.out, "eval")
    checkpoints = {"GAVE": os.path.join(run, LAST)}
    if args.pretrained:
        checkpoints[PRETRAINED_ROW] = args.pretrained
    device = pick_device(args.device)
    data = DataConfig(dataset="synthetic", split="test", size=args.size, scenes=args.eval_scenes, pairs_per_scene=4)
    methods = evaluate.with_refined(evaluate.methods_for(checkpoints, baselines, device, "boost", seed=args.seed),
                                    refine, rows=["GAVE"])
    evaluate.evaluate_and_write(methods, data, device, results_dir,
                                f"Evaluation on synthetic (test, {{pairs}} pairs, {args.size}x{args.size}, "
                                f"boost alignment)", seed=args.seed)
    print(f"[demo] checkpoint: {os.path.join(run, LAST)}\n[demo] logs: {os.path.join(run, 'log.csv')} "
          f"and {os.path.join(run, 'tensorboard')}\n[demo] tables: {results_dir}/results.md, .json, .csv",
          file=sys.stderr)


if __name__ == "__main__":
    main()
