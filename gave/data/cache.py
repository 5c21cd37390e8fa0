"""An in-memory copy of a dataset: every pair loaded once, in parallel worker processes,
for runs that go over the same pairs many times (the synthetic pairs are ray-cast on the
CPU, which can otherwise starve a GPU)."""

import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm


def loader_workers(dataset, workers):
    """The loader processes to read `dataset` with: `workers`, but none for pairs already in
    memory or made on a GPU (SyntheticPairs(device=...): CUDA is the training process's)."""
    if isinstance(dataset, InMemory) or getattr(dataset, "device", torch.device("cpu")).type != "cpu":
        return 0
    return workers


class InMemory(Dataset):
    def __init__(self, dataset, workers=0, progress=True, desc="loading pairs"):
        loader = DataLoader(dataset, batch_size=None, shuffle=False, num_workers=loader_workers(dataset, workers))
        self.items = [_owned(item) for item in tqdm(loader, total=len(dataset), desc=desc, unit="pair",
                                                    disable=not progress, dynamic_ncols=True)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _owned(item):
    # Tensors from worker processes sit in shared memory, one file descriptor each: copy
    # them into ordinary memory so that a cache of thousands holds none open.
    return {k: v.clone() if torch.is_tensor(v) else v for k, v in item.items()}
