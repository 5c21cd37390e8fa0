"""gave.train: exact resume, atomic checkpoints, Ctrl-C, config files and overrides,
model choices, supervised mode, two gloo processes ending with identical weights; a run is
never overwritten unasked, options are checked where they are read, and resume takes the
checkpoint's config."""

import csv
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

import gave.train as train_mod
from gave import checkpoint as ckpt_mod
from gave.checkpoint import LAST, load_checkpoint, save_atomic
from gave.config import ConfigError, DataConfig, TrainConfig, add_arguments, from_args
from gave.train import train
from tests.conftest import NO_CUDA

DATA = DataConfig(dataset="synthetic", size=32, scenes=2, pairs_per_scene=4)
TINY = dict(data=DATA, batch_size=2, device="cpu", log_every=1, checkpoint_every=2)


def _losses(out):
    with open(os.path.join(out, "log.csv")) as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f)}


def test_resume_continues_exactly(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    # 8 pairs, batch 2: 4 steps per epoch, so step 5 starts the second epoch
    train(TrainConfig(**TINY, steps=5, out=a), progress=False)
    train(TrainConfig(**TINY, steps=3, out=b), progress=False)
    assert load_checkpoint(os.path.join(b, LAST))["step"] == 3
    train(TrainConfig(**TINY, steps=5, out=b, resume=True), progress=False)
    full, resumed = _losses(a), _losses(b)
    assert set(resumed) == {1, 2, 3, 4, 5}
    for step in (4, 5):
        assert resumed[step] == full[step], f"step {step}: {resumed[step]} != {full[step]}"
    wa = load_checkpoint(os.path.join(a, LAST))["model"]
    wb = load_checkpoint(os.path.join(b, LAST))["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_checkpoint_holds_model_optimiser_step_and_config(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**TINY, steps=2, out=out, fusion="affine"), progress=False)
    ckpt = load_checkpoint(os.path.join(out, LAST))
    assert ckpt["step"] == 2 and ckpt["config"]["fusion"] == "affine"
    assert ckpt["optimizer"]["state"] and ckpt["model"]
    model, config = ckpt_mod.model_from_checkpoint(os.path.join(out, LAST))
    assert config.fusion == "affine" and model.encoder.fusion == "affine"
    assert os.listdir(out).count(LAST) == 1 and not [f for f in os.listdir(out) if ".tmp" in f]


def test_save_atomic_keeps_the_old_checkpoint_when_writing_fails(tmp_path, monkeypatch):
    path = str(tmp_path / "ckpt.pt")
    save_atomic({"step": 1}, path)

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_atomic({"step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path)["step"] == 1


def test_ctrl_c_leaves_a_usable_checkpoint(tmp_path, monkeypatch):
    out = str(tmp_path / "run")
    calls = {"n": 0}
    real = train_mod.to_device

    def interrupt_third_batch(batch, device):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(batch, device)

    monkeypatch.setattr(train_mod, "to_device", interrupt_third_batch)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(**dict(TINY, checkpoint_every=100), steps=10, out=out), progress=False)
    monkeypatch.undo()
    ckpt = load_checkpoint(os.path.join(out, LAST))
    assert ckpt["step"] == 2
    train(TrainConfig(**TINY, steps=3, out=out, resume=True), progress=False)
    assert load_checkpoint(os.path.join(out, LAST))["step"] == 3
    assert sorted(_losses(out)) == [1, 2, 3]  # no step logged twice


def test_config_file_then_flags(tmp_path):
    parser = add_arguments(__import__("argparse").ArgumentParser())
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("fusion: concat\nlr: 0.001\nbatch_size: 4\n")
    config = from_args(parser.parse_args(["--config", str(yaml_file), "--batch-size", "2", "--amp"]))
    assert (config.fusion, config.lr, config.batch_size, config.amp) == ("concat", 0.001, 2, True)
    assert config.eps == 1e-4 and config.weight_decay == 1e-6 and config.batch_size == 2
    toml_file = tmp_path / "c.toml"
    toml_file.write_text('model = "urr-rgbd"\nsteps = 7\n')
    config = from_args(parser.parse_args(["--config", str(toml_file)]))
    assert (config.model, config.steps) == ("urr-rgbd", 7)
    (tmp_path / "bad.yaml").write_text("learning_rate: 0.1\n")
    with pytest.raises(ValueError, match="unknown option 'learning_rate'"):
        from_args(parser.parse_args(["--config", str(tmp_path / "bad.yaml")]))
    (tmp_path / "bad2.yaml").write_text("steps: many\n")
    with pytest.raises(ValueError, match="'steps' must be int"):
        from_args(parser.parse_args(["--config", str(tmp_path / "bad2.yaml")]))
    nested = tmp_path / "nested.toml"
    nested.write_text('steps = 3\n[data]\ndataset = "tum"\nroot = "frames"\nsize = 64\n')
    config = from_args(parser.parse_args(["--config", str(nested), "--spacing", "5"]))
    assert (config.steps, config.data.dataset, config.data.size, config.data.spacing) == (3, "tum", 64, 5)


def test_paper_defaults():
    c = TrainConfig()
    assert (c.lr, c.eps, c.weight_decay, c.batch_size, c.data.size) == (1e-4, 1e-4, 1e-6, 8, 128)


@pytest.mark.parametrize("model,supervised", [("urr-rgb", False), ("urr-rgbd", False), ("gave", True)])
def test_models_and_supervised_mode_train(tmp_path, model, supervised):
    out = str(tmp_path / model)
    train(TrainConfig(**TINY, steps=2, out=out, model=model, supervised=supervised), progress=False)
    losses = _losses(out)
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(v)) for v in losses.values())


def test_amp_needs_cuda(tmp_path):
    with pytest.raises(ValueError, match="--amp needs a CUDA device"):
        train(TrainConfig(**TINY, steps=1, out=str(tmp_path), amp=True), progress=False)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    model = train(TrainConfig(**TINY, steps=3, out=out), progress=False)
    torch.save(model.state_dict(), os.path.join(result_dir, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def test_two_gloo_processes_end_with_identical_weights(tmp_path):
    out, results = str(tmp_path / "run"), str(tmp_path)
    mp.spawn(_ddp_worker, args=(2, _free_port(), out, results), nprocs=2, join=True)
    w0, w1 = (torch.load(os.path.join(results, f"rank{r}.pt")) for r in (0, 1))
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    start = TrainConfig(**TINY)
    torch.manual_seed(start.seed)
    initial = ckpt_mod.build_model(start).state_dict()
    assert any(not torch.equal(initial[k], w0[k]) for k in w0 if w0[k].is_floating_point())  # it trained
    assert load_checkpoint(os.path.join(out, LAST))["step"] == 3  # rank 0 wrote the checkpoint


def test_shipped_configs_parse():
    import argparse
    import glob

    parser = add_arguments(argparse.ArgumentParser())
    files = glob.glob(os.path.join(os.path.dirname(__file__), "..", "configs", "*"))
    assert files
    for f in files:
        config = from_args(parser.parse_args(["--config", f]))
        assert config.model == "gave" and config.steps > 0


def test_exported_float16_weights_load_and_give_the_same_features(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**TINY, steps=1, out=out), progress=False)
    small = str(tmp_path / "small.pt")
    ckpt_mod.export_weights(os.path.join(out, LAST), small)
    assert os.path.getsize(small) < 0.6 * os.path.getsize(os.path.join(out, LAST))
    full, _ = ckpt_mod.model_from_checkpoint(os.path.join(out, LAST))
    half, _ = ckpt_mod.model_from_checkpoint(small)
    rgb, depth = torch.rand(1, 3, 32, 32) * 2 - 1, torch.rand(1, 1, 32, 32) + 1
    with torch.no_grad():
        a, b = full.eval().features(rgb, depth), half.eval().features(rgb, depth)
    assert next(half.parameters()).dtype == torch.float32
    torch.testing.assert_close(b, a, rtol=0, atol=2e-2 * a.abs().max().item())


def _cli(argv, cwd=None):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "gave.train", *argv], capture_output=True, text=True, timeout=600,
                          cwd=cwd)


TINY_FLAGS = ["--size", "32", "--scenes", "2", "--pairs-per-scene", "4", "--batch-size", "2", "--device", "cpu",
              "--log-every", "1", "--checkpoint-every", "2", "--no-cache"]


def test_a_folder_holding_a_run_is_not_overwritten_unasked(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**TINY, steps=3, out=out), progress=False)
    before = (open(os.path.join(out, LAST), "rb").read(), open(os.path.join(out, "log.csv")).read())
    with pytest.raises(FileExistsError, match="holds a checkpoint at step 3: pass --resume"):
        train(TrainConfig(**TINY, steps=2, out=out), progress=False)
    assert (open(os.path.join(out, LAST), "rb").read(), open(os.path.join(out, "log.csv")).read()) == before
    done = _cli([*TINY_FLAGS, "--steps", "2", "--out", out])
    assert done.returncode != 0 and "holds a checkpoint at step 3" in done.stderr
    train(TrainConfig(**TINY, steps=2, out=out, overwrite=True), progress=False)  # asked: a new run
    assert load_checkpoint(os.path.join(out, LAST))["step"] == 2 and sorted(_losses(out)) == [1, 2]


def test_nothing_is_written_when_the_data_is_bad(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**TINY, steps=3, out=out), progress=False)
    log = open(os.path.join(out, "log.csv")).read()
    bad = dict(TINY, data=DataConfig(dataset="3dmatch", root=str(tmp_path / "nowhere"), size=32))
    with pytest.raises(ValueError):
        train(TrainConfig(**bad, steps=2, out=out, overwrite=True), progress=False)
    assert open(os.path.join(out, "log.csv")).read() == log and load_checkpoint(os.path.join(out, LAST))["step"] == 3


@pytest.mark.parametrize("flag, value, words", [
    ("--batch-size", "0", "must be >= 1"), ("--checkpoint-every", "0", "must be >= 1"),
    ("--log-every", "0", "must be >= 1"), ("--size", "7", "must be >= 16"), ("--size", "0", "must be >= 16"),
    ("--size", "36", "multiple of 8"), ("--steps", "-1", "must be >= 1"), ("--lr", "-1", "must be > 0"),
    ("--n-group", "5", "must divide 64"), ("--frames", "0.7", "START:STOP"), ("--workers", "-2", "must be >= 0"),
    ("--intrinsics", "500,500,nan,240", "four finite numbers"), ("--scales", "4", "must be <= 3")])
def test_numeric_options_are_checked_at_parse_time(tmp_path, flag, value, words):
    done = _cli([flag, value, "--out", str(tmp_path / "run")])
    assert done.returncode == 2 and words in done.stderr and "Traceback" not in done.stderr
    assert not os.path.exists(tmp_path / "run")
    name = flag[2:].replace("-", "_")
    (tmp_path / "c.yaml").write_text(f"{name}: {value}\n")
    done = _cli(["--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run")])
    assert done.returncode == 2 and name in done.stderr and "Traceback" not in done.stderr


def test_resume_takes_the_checkpoint_config_and_refuses_contradictions(tmp_path):
    out = str(tmp_path / "run")
    assert _cli([*TINY_FLAGS, "--steps", "2", "--out", out, "--fusion", "affine"]).returncode == 0
    for flag, value in (("--lr", "0.5"), ("--size", "64"), ("--fusion", "llt"), ("--n-group", "8"),
                        ("--model", "urr-rgb")):
        done = _cli(["--out", out, "--resume", flag, value])
        assert done.returncode == 2 and f"{flag} " in done.stderr and "contradicts the checkpoint" in done.stderr
        assert "Traceback" not in done.stderr and "missing keys" not in done.stderr.lower()
    done = _cli(["--out", out, "--resume", "--steps", "3", "--log-every", "5"])  # may change; the rest is the run's
    assert done.returncode == 0, done.stderr
    ckpt = load_checkpoint(os.path.join(out, LAST))
    assert ckpt["step"] == 3 and ckpt["config"]["fusion"] == "affine" and ckpt["config"]["data"]["size"] == 32


def test_stale_temporaries_of_a_killed_save_are_removed(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**TINY, steps=2, out=out), progress=False)
    stale = os.path.join(out, LAST + ".tmp-99999")
    open(stale, "wb").write(b"half a checkpoint")
    train(TrainConfig(**TINY, steps=3, out=out, resume=True), progress=False)
    assert not os.path.exists(stale)


def test_a_resume_after_a_kill_logs_each_step_once(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(**dict(TINY, checkpoint_every=2), steps=3, out=out), progress=False)
    # As a SIGKILL after step 3 was logged but before it was checkpointed would leave it:
    ckpt = load_checkpoint(os.path.join(out, LAST))
    ckpt["step"] = 2
    save_atomic(ckpt, os.path.join(out, LAST))
    train(TrainConfig(**TINY, steps=4, out=out, resume=True), progress=False)
    with open(os.path.join(out, "log.csv")) as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4]


def test_pairs_without_valid_depth_are_data_errors_naming_the_frames(tmp_path):
    from gave.data import DataError, FramePairs
    from gave.data.io import Frame
    from PIL import Image
    import numpy as np

    frames = []
    for n in range(3):
        Image.fromarray(np.full((48, 64, 3), 100, np.uint8)).save(tmp_path / f"{n}.color.png")
        Image.fromarray(np.zeros((48, 64), np.uint16)).save(tmp_path / f"{n}.depth.png")
        frames.append(Frame(str(tmp_path / f"{n}.color.png"), str(tmp_path / f"{n}.depth.png"), np.eye(4),
                            np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), n))
    pairs = FramePairs([frames], spacing=1, size=32)
    with pytest.raises(DataError, match=r"0\.depth\.png: depth at 0\.0% of the pixels"):
        pairs[0]
    with pytest.raises(DataError, match="none of its 2 pairs has enough valid depth"):
        FramePairs([frames], spacing=1, size=32, skip_invalid=True)


def _tiny_model_and_batch():
    from gave.checkpoint import build_model
    from gave.data import SyntheticPairs

    config = TrainConfig(**TINY, steps=3, out="unused")
    torch.manual_seed(config.seed)
    model = build_model(config).train()
    batch = torch.utils.data.default_collate([SyntheticPairs(1, 2, 32)[i] for i in range(2)])
    return config, model, batch


def test_the_optimiser_is_adam_with_the_configs_settings_fused_only_on_cuda():
    config, model, _ = _tiny_model_and_batch()
    cpu = train_mod.make_optimiser(model, config, torch.device("cpu"))
    group = cpu.param_groups[0]
    assert isinstance(cpu, torch.optim.Adam) and group["fused"] is None and group["foreach"] is None
    assert (group["lr"], group["eps"], group["weight_decay"]) == (config.lr, config.eps, config.weight_decay)
    # The choice by device name (torch also runs fused Adam on CPU parameters).
    cuda = train_mod.make_optimiser(model, config, "cuda")
    assert cuda.param_groups[0]["fused"] is True
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    cuda.step()
    # A state saved by a fused run continues with this device's implementation.
    resumed = train_mod.make_optimiser(model, config, "cpu", cuda.state_dict())
    assert resumed.param_groups[0]["fused"] is None
    p = next(model.parameters())
    assert torch.equal(resumed.state[p]["exp_avg"], cuda.state[p]["exp_avg"])


def test_training_steps_from_the_same_seed_give_the_same_losses_and_weights():
    runs = []
    for _ in range(2):
        config, model, batch = _tiny_model_and_batch()
        optimiser = train_mod.make_optimiser(model, config, "cpu")
        losses = [train_mod.training_step(model, optimiser, batch, config, step)["loss"].item() for step in range(3)]
        runs.append((losses, model.state_dict()))
    (a, wa), (b, wb) = runs
    assert a == b and len(set(a)) == 3  # (three different steps)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
def test_fused_adam_on_cuda_follows_the_default_implementation():
    config, model, _ = _tiny_model_and_batch()
    assert train_mod.make_optimiser(model.cuda(), config, "cuda").param_groups[0]["fused"] is True
    params = [torch.nn.Parameter(torch.randn(1000, device="cuda")) for _ in range(3)]
    copies = [torch.nn.Parameter(p.detach().clone()) for p in params]
    fused = torch.optim.Adam(params, lr=config.lr, eps=config.eps, weight_decay=config.weight_decay, fused=True)
    plain = torch.optim.Adam(copies, lr=config.lr, eps=config.eps, weight_decay=config.weight_decay)
    g = torch.Generator(device="cuda").manual_seed(0)
    for _ in range(5):
        for p, q in zip(params, copies):
            p.grad = torch.randn(p.shape, device="cuda", generator=g)
            q.grad = p.grad.clone()
        fused.step()
        plain.step()
    for p, q in zip(params, copies):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)
