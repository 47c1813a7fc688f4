"""Data-parallel training on CPU with gloo: 2 processes × batch b equal 1 process × batch 2b,
and a killed 2-process run resumes on 1 process (another world size) as if never stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from model.training.distributed import DistContext, ShardedSampler, enable_gradient_checkpointing
from model.training.settings import TrainSettings, load_settings
from model.training.targets import prepare_training_input
from model.training.train import ResumableSampler, Trainer

REPO = Path(__file__).resolve().parents[2]
# Every loss term a per-sample mean (the depth-map L1 averages pixels over the whole batch).
WEIGHTS = {
    "uv": 1.0,
    "depth": 1.0,
    "size": 1.0,
    "rotation": 1.0,
    "height": 1.0,
    "xyz": 1.0,
    "depth_map": 0.0,
    "text": 1.0,
    "dense": 1.0,
    "select": 0.5,
}


def _cli(out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "model.cli",
        "train",
        "--config",
        "tiny",
        "--data",
        "synthetic:0:32",
        "--prompt-kinds",
        "caption",
        "--batch-size",
        "2",
        "--lr",
        "3e-3",
        "--warmup-steps",
        "1",
        "--threads",
        "1",
        "--no-progress",
        "--set",
        f"loss_weights={json.dumps(WEIGHTS)}",
        "--out",
        str(out),
        *extra,
    ]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    return {**env, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _reference(run: Path, out: Path, steps: int) -> Trainer:
    """One process, the run's settings, batch 2× the run's per-process batch."""
    saved = load_settings(run).to_dict()
    settings = TrainSettings.from_dict({**saved, "batch_size": 4, "steps": steps, "out": str(out)})
    settings.plot = False
    trainer = Trainer(settings)
    trainer.train()
    return trainer


def _curve(run: Path) -> list[tuple[int, float]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [(r["step"], r["total"]) for r in map(json.loads, lines)]


def _assert_same_weights(run: Path, trainer: Trainer) -> None:
    saved = load_file(str(run / "checkpoint.safetensors"))
    ours = trainer.model.state_dict()
    assert saved.keys() <= ours.keys() and len(saved) > 20
    bad = {}
    for key, value in saved.items():
        diff = float((value.double() - ours[key].double()).abs().max()) if value.numel() else 0.0
        # Adam divides by √v: the near-zero first gradients of fresh LoRA factors turn the
        # all-reduce's rounding (~1e-7) into ~1e-5 in the weights (lr 3e-3). Far below a step.
        if diff > 1e-4:
            bad[key] = diff
    # The readout's key bias adds the same logit to every cell: softmax ignores it, its true
    # gradient is 0, so Adam turns pure rounding noise into lr-sized steps of either sign.
    assert set(bad) <= {"heads.readout.k.bias"}, bad


@pytest.mark.slow
def test_two_processes_equal_one_process_with_double_batch(tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    done = subprocess.run(
        _cli(run, "--nproc", "2", "--steps", "4"),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert len(summary) == 1 and summary[0]["samples"] == 4 * 4  # rank 0 alone reports
    state = json.loads((run / "trainer_state.json").read_text())
    assert (state["world_size"], state["global_batch"], state["samples"]) == (2, 4, 16)
    reference = _reference(run, tmp_path / "one", steps=4)
    curve = _curve(run)
    assert [s for s, _ in curve] == [1, 2, 3, 4]
    ref = [r["total"] for r in reference.history]
    assert curve[0][1] != curve[-1][1]  # it trained
    for (_, got), want in zip(curve, ref, strict=True):
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5)
    _assert_same_weights(run, reference)


@pytest.mark.slow
def test_fsdp_two_processes_match_one_process_and_save_a_loadable_checkpoint(
    tmp_path: Path,
) -> None:
    from model.pipeline.grounder import Grounder

    run = tmp_path / "fsdp"
    done = subprocess.run(
        _cli(run, "--nproc", "2", "--fsdp", "--steps", "3"),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    reference = _reference(run, tmp_path / "one", steps=3)
    for (_, got), want in zip(_curve(run), [r["total"] for r in reference.history], strict=True):
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5)
    _assert_same_weights(run, reference)  # the gathered full state, written by rank 0
    assert Grounder.from_pretrained(run / "checkpoint.safetensors").config.name == "tiny"
    resumed = subprocess.run(
        [sys.executable, "-m", "model.cli", "train", "--resume", str(run), "--steps", "4"],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert resumed.returncode == 2 and "resuming FSDP runs is not implemented" in resumed.stderr


@pytest.mark.slow
def test_killed_two_process_run_resumes_on_one_process(tmp_path: Path) -> None:
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        _cli(run, "--nproc", "2", "--steps", "15", "--checkpoint-every", "5"),
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: torchrun and both workers
    )
    state_path = run / "trainer_state.json"
    try:
        deadline = time.monotonic() + 240
        while not state_path.is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    saved_step = json.loads(state_path.read_text())["step"]
    assert saved_step == 5  # killed between the step-5 and step-10 checkpoints
    resumed = subprocess.run(
        [sys.executable, "-m", "model.cli", "train", "--resume", str(run), "--no-progress"],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    state = json.loads(state_path.read_text())
    # One process now, the same global batch of 4: 4 per process.
    assert (state["step"], state["world_size"], state["global_batch"]) == (15, 1, 4)
    assert state["settings"]["batch_size"] == 4
    reference = _reference(run, tmp_path / "straight", steps=15)
    curve = _curve(run)
    assert [s for s, _ in curve] == list(range(1, 16))
    for (_, got), want in zip(curve, [r["total"] for r in reference.history], strict=True):
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5)
    _assert_same_weights(run, reference)


def test_sharded_sampler_splits_each_global_batch() -> None:
    stream = ResumableSampler(10, seed=3)
    whole = [i for _, i in zip(range(12), stream, strict=False)]
    ranks = []
    for rank in range(2):
        sampler = ShardedSampler(stream, per_rank=3, ctx=DistContext(rank, 2))
        ranks.append([i for _, i in zip(range(6), sampler, strict=False)])
    assert ranks[0] == whole[0:3] + whole[6:9]
    assert ranks[1] == whole[3:6] + whole[9:12]


def test_gradient_checkpointing_gives_the_same_gradients(tmp_path: Path) -> None:
    def grads(checkpointed: bool) -> dict[str, torch.Tensor]:
        settings = TrainSettings(
            config="tiny",
            data="synthetic:0:4",
            steps=1,
            batch_size=2,
            out=str(tmp_path / f"gc{checkpointed}"),
            progress=False,
            plot=False,
            grad_checkpointing=checkpointed,
        )
        trainer = Trainer(settings)
        items = [
            prepare_training_input(
                trainer.samples[i], trainer.grounder.config, trainer.grounder.tokenizer
            )
            for i in range(2)
        ]
        trainer.loss_fn(trainer.model.collate(items))["total"].backward()
        return {
            n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None
        }

    plain, recomputed = grads(False), grads(True)
    assert plain.keys() == recomputed.keys() and len(plain) > 10
    for key in plain:
        torch.testing.assert_close(plain[key], recomputed[key], atol=1e-6, rtol=1e-5, msg=key)


def test_gradient_checkpointing_wraps_each_block_once(tmp_path: Path) -> None:
    from model.network.config import LLMI3DConfig
    from model.network.llmi3d import LLMI3D

    model = LLMI3D(LLMI3DConfig.from_name("tiny"))
    assert enable_gradient_checkpointing(model) == 2 + 1  # 2 LLM blocks + 1 ViT block
    forward = model.decoder.blocks[0].forward
    enable_gradient_checkpointing(model)
    assert model.decoder.blocks[0].forward is forward


def test_fsdp_needs_several_processes(tmp_path: Path) -> None:
    from model.cli import main

    assert (
        main(["train", "--config", "tiny", "--steps", "1", "--fsdp", "--out", str(tmp_path)]) == 2
    )


def test_shutdown_leaves_the_process_group(tmp_path: Path) -> None:
    """`llmi3d train` under torchrun ends each rank with `shutdown`: the group destroyed, not
    left to the interpreter's exit (where gloo's threads could abort a finished rank)."""
    import torch.distributed as dist

    from model.training.distributed import shutdown

    shutdown()  # no group: nothing to do
    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1
    )
    assert dist.is_initialized()
    shutdown()
    assert not dist.is_initialized()
    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store2'}", rank=0, world_size=1
    )
    shutdown(wait=False)  # after a failed run: no barrier, the group still destroyed
    assert not dist.is_initialized()
