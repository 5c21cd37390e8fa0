"""The main job: python -m gave.demo

A short unsupervised GAVE training on the embedded synthetic dataset, then evaluation on
held-out synthetic scenes against the identity pose and SIFT + RANSAC, ending with the
metric tables and where the checkpoint, logs and tables went. Defaults take a few
minutes on a 2-core CPU; on a GPU raise --steps and --size."""

import argparse
import os
import sys

from . import evaluate
from .config import TrainConfig
from .train import LAST, train

# A small GAVE trained on the real 7-Scenes frames (results/comparison-cpu-64px/README.md).
PRETRAINED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results",
                          "comparison-cpu-64px", "gave_7scenes_seed0_fp16.pt")


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m gave.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/demo", help="checkpoint, logs and result tables go here")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--size", type=int, default=64, help="square image size (divisible by 8)")
    p.add_argument("--scenes", type=int, default=24, help="synthetic training scenes")
    p.add_argument("--eval-scenes", type=int, default=12, help="held-out synthetic scenes")
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pretrained", default=PRETRAINED if os.path.isfile(PRETRAINED) else "",
                   help="also evaluate this checkpoint ('' for none; default: the committed 7-Scenes GAVE)")
    args = p.parse_args(argv)
    run = os.path.join(args.out, "train")
    config = TrainConfig(model="gave", fusion="llt", dataset="synthetic", size=args.size,
                         scenes=args.scenes, pairs_per_scene=8, batch_size=args.batch_size,
                         steps=args.steps, device=args.device, seed=args.seed, out=run,
                         log_every=10, checkpoint_every=50)
    print(f"[demo] 1/2 training GAVE (unsupervised) for {args.steps} steps on synthetic RGB-D pairs "
          f"({args.size}x{args.size}, batch {args.batch_size})", file=sys.stderr)
    train(config)
    print("[demo] 2/2 evaluating on held-out synthetic scenes against identity and SIFT + RANSAC",
          file=sys.stderr)
    results_dir = os.path.join(args.out, "eval")
    pretrained = ["--checkpoint", f"GAVE (committed, trained on 7-Scenes)={args.pretrained}"] if args.pretrained else []
    evaluate.run(["--checkpoint", f"GAVE={os.path.join(run, LAST)}", *pretrained, "--baselines", "identity,sift",
                   "--dataset", "synthetic", "--split", "test", "--size", str(args.size),
                   "--scenes", str(args.eval_scenes), "--pairs-per-scene", "4", "--device", args.device,
                   "--seed", str(args.seed), "--out", results_dir])
    print(f"[demo] checkpoint: {os.path.join(run, LAST)}\n[demo] logs: {os.path.join(run, 'log.csv')} "
          f"and {os.path.join(run, 'tensorboard')}\n[demo] tables: {results_dir}/results.md, .json, .csv",
          file=sys.stderr)


if __name__ == "__main__":
    main()
