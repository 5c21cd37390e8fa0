"""Paths beside a clone of the repository (absent from an installed wheel): the shared
real RGB-D frames next to the clone and the GAVE checkpoints committed under results/.
The one home of these paths: the demo, the comparison, the benchmarks and the tests take
them from here."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.path.join(ROOT, "..", "shared", "data")
SEVEN_SCENES = os.path.join(SHARED_DATA, "7scenes-redkitchen")
# GAVE trained on the first 70% of the 7-Scenes frames: at 128x128 on a GPU (bench
# evaluate's default) and at 64x64 on a CPU (the demo's committed-checkpoint row).
COMMITTED_GAVE_128 = os.path.join(ROOT, "results", "comparison-gpu-128px", "gave_7scenes_seed0_fp16.pt")
COMMITTED_GAVE_64 = os.path.join(ROOT, "results", "comparison-cpu-64px", "gave_7scenes_seed0_fp16.pt")
