# python -m gave.train --config configs/gave_synthetic.yaml   (flags override these)
# The paper's optimisation defaults, GAVE (multi-scale LLT) on the embedded synthetic data.
model: gave
fusion: llt
n_grid: 3
n_group: 16
scales: 2
dataset: synthetic
scenes: 64
pairs_per_scene: 8
size: 128
batch_size: 8
steps: 2000
lr: 1.0e-4
eps: 1.0e-4
weight_decay: 1.0e-6
seed: 0
out: runs/gave_synthetic
