"""Training: the loss goes down, resume is exact, checkpoints reproduce predictions."""

from __future__ import annotations

import json
import math
from itertools import islice

import numpy as np
import pytest
import torch

from model.data.synthetic import SyntheticDataset
from model.pipeline.grounder import Grounder
from model.training.evaluate import grounding_input
from model.training.settings import TrainSettings, load_settings, parse_overrides
from model.training.state import WeightEMA, optimizer_from_safetensors, optimizer_to_safetensors
from model.training.targets import prepare_training_input
from model.training.train import ResumableSampler, Trainer, WarmupCosine, _amp_plan, train


def _settings(tmp_path, **kw) -> TrainSettings:
    base = {
        "config": "tiny",
        "data": "synthetic:0:8",
        "steps": 4,
        "batch_size": 4,
        "lr": 3e-3,
        "warmup_steps": 1,
        "out": str(tmp_path / "run"),
        "checkpoint_every": 1000,
        "progress": False,
        "threads": 1,  # far faster than 2 threads on a shared CPU
        "plot": False,
    }
    base.update(kw)
    return TrainSettings(**base)


def _fixed_loss(trainer: Trainer, samples) -> float:
    model = trainer.model
    model.eval()
    with torch.no_grad():
        items = [
            prepare_training_input(s, trainer.grounder.config, trainer.grounder.tokenizer)
            for s in samples
        ]
        loss = float(model.loss(model.collate(items))["total"])
    model.train()
    return loss


def test_a_few_steps_reduce_the_loss_on_a_fixed_set(tmp_path):
    settings = _settings(tmp_path, steps=8, prompt_kinds=("box",), plot=True)
    trainer = Trainer(settings)
    fixed = list(SyntheticDataset(0, 8, prompt_kinds=("box",)))
    before = _fixed_loss(trainer, fixed)
    result = trainer.train()
    after = _fixed_loss(trainer, fixed)
    assert result.steps == 8
    print(f"fixed-set loss {before:.3f} -> {after:.3f}")
    assert after < 0.9 * before, (before, after)
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["step"] for r in records] == list(range(1, 9))
    assert {"total", "lr", "samples_per_s", "elapsed_s"} <= set(records[0])
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 1000


def test_bad_training_settings(tmp_path):
    with pytest.raises(ValueError, match="steps or time_budget_min"):
        TrainSettings(out=str(tmp_path))
    with pytest.raises(ValueError, match="steps must be"):
        _settings(tmp_path, steps=0)
    with pytest.raises(ValueError, match="prompt_kinds"):
        _settings(tmp_path, prompt_kinds=("caption", "poem"))
    with pytest.raises(ValueError, match="unknown model config"):
        Trainer(_settings(tmp_path, config="huge"))
    with pytest.raises(ValueError, match="unknown config keys"):
        Trainer(_settings(tmp_path, overrides={"n_layers": 3}))
    with pytest.raises(ValueError, match="SEED must be an integer"):
        Trainer(_settings(tmp_path, data="synthetic:zero:8"))
    with pytest.raises(ValueError, match="bad data spec"):
        Trainer(_settings(tmp_path, data="no/such/file.json"))


def test_resume_equals_uninterrupted_training(tmp_path):
    straight = Trainer(_settings(tmp_path / "a"))
    straight.train()

    first = Trainer(_settings(tmp_path / "b"))
    first.train(until_step=2)  # as if interrupted after 2 of 4 steps
    assert load_settings(tmp_path / "b" / "run").steps == 4
    resumed = Trainer(load_settings(tmp_path / "b" / "run"), resume=tmp_path / "b" / "run")
    assert resumed.step == 2
    resumed.train()

    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    # ...and the run did move the weights: resume is not trivially equal to the start.
    fresh = Trainer(_settings(tmp_path / "c")).model.state_dict()
    assert any(not torch.allclose(fresh[k].float(), a[k].float()) for k in a)
    lines = (tmp_path / "b" / "run" / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines]
    assert steps == [1, 2, 3, 4]


def test_mixed_precision_runs_under_bf16_autocast_with_float32_weights(tmp_path):
    """`--amp` on CPU: bf16 autocast (no GradScaler), losses a little off the fp32 run's, and the
    weights and the checkpoint stay float32."""
    full = Trainer(_settings(tmp_path / "fp32", steps=2))
    full.train()
    mixed = Trainer(_settings(tmp_path / "bf16", steps=2, amp=True))
    assert mixed.autocast_dtype == torch.bfloat16 and not mixed.scaler.is_enabled()
    mixed.train()

    def first_losses(run: str) -> dict[str, float]:
        line = (tmp_path / run / "run" / "metrics.jsonl").read_text().splitlines()[0]
        return json.loads(line)

    a, b = first_losses("fp32"), first_losses("bf16")
    assert math.isfinite(b["total"])
    assert b["total"] != a["total"]  # autocast really ran the forward in bf16...
    assert b["total"] == pytest.approx(a["total"], rel=0.05)  # ...and stayed close to fp32
    assert all(p.dtype == torch.float32 for p in mixed.model.parameters())
    saved = Grounder.from_pretrained(tmp_path / "bf16" / "run" / "checkpoint.safetensors")
    assert all(p.dtype == torch.float32 for p in saved.model.parameters())


def test_amp_plan_picks_bf16_and_falls_back_to_fp16_with_a_scaler(monkeypatch):
    assert _amp_plan(torch.device("cpu"), amp=False) == (None, False)
    assert _amp_plan(torch.device("cpu"), amp=True) == (torch.bfloat16, False)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert _amp_plan(torch.device("cuda"), amp=True) == (torch.bfloat16, False)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)  # e.g. a V100
    assert _amp_plan(torch.device("cuda"), amp=True) == (torch.float16, True)


def test_weight_ema_averages_and_swaps_back():
    layer = torch.nn.Linear(2, 1, bias=False)
    frozen = torch.nn.Linear(2, 1, bias=False).requires_grad_(False)
    model = torch.nn.ModuleDict({"trained": layer, "frozen": frozen})
    with torch.no_grad():
        layer.weight.fill_(0.0)
    ema = WeightEMA(model, decay=0.5)
    assert set(ema.shadow) == {"trained.weight"}  # only what trains is averaged
    for _ in range(20):
        with torch.no_grad():
            layer.weight.fill_(1.0)
        ema.update()
    # warm-up: d = min(0.5, (1+n)/(10+n)) = 0.1, 0.18, ... so the average nears 1 geometrically
    expected = 1.0 - math.prod(min(0.5, (1 + n) / (10 + n)) for n in range(20))
    torch.testing.assert_close(ema.shadow["trained.weight"], torch.full((1, 2), expected))
    with torch.no_grad():
        layer.weight.fill_(3.0)
    with ema.applied():
        torch.testing.assert_close(layer.weight, torch.full((1, 2), expected))
    torch.testing.assert_close(layer.weight, torch.full((1, 2), 3.0))  # trained weights back
    with pytest.raises(ValueError, match="decay"):
        WeightEMA(model, decay=1.0)
    with pytest.raises(ValueError, match="missing"):
        ema.load_state_tensors({}, updates=0)


def test_ema_checkpoint_is_saved_and_resumes_exactly(tmp_path):
    straight = Trainer(_settings(tmp_path / "a", ema_decay=0.9))
    straight.train()
    run = tmp_path / "a" / "run"
    ema_card = json.loads((run / "ema.json").read_text())
    assert ema_card["training"]["ema_decay"] == 0.9
    from safetensors.torch import load_file

    raw, averaged = (
        load_file(str(run / "checkpoint.safetensors")),
        load_file(str(run / "ema.safetensors")),
    )
    assert raw.keys() == averaged.keys()
    assert any(not torch.equal(raw[k], averaged[k]) for k in raw)  # a different set of weights
    loaded = Grounder.from_pretrained(run / "ema.safetensors")  # and a loadable checkpoint
    sample = SyntheticDataset(5, 1, prompt_kinds=("box",))[0]
    assert len(loaded.ground([loaded.prepare(grounding_input(sample))])) == 1

    first = Trainer(_settings(tmp_path / "b", ema_decay=0.9))
    first.train(until_step=2)
    resumed = Trainer(load_settings(tmp_path / "b" / "run"), resume=tmp_path / "b" / "run")
    assert resumed.ema is not None and resumed.ema.updates == 2
    resumed.train()
    for name, value in straight.ema.shadow.items():
        torch.testing.assert_close(resumed.ema.shadow[name], value, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="ema_decay"):
        _settings(tmp_path, ema_decay=1.0)


def test_resume_from_a_directory_that_is_no_run(tmp_path):
    with pytest.raises(ValueError, match=r"trainer_state\.json"):
        load_settings(tmp_path)
    with pytest.raises(ValueError, match=r"trainer_state\.json"):
        Trainer(_settings(tmp_path), resume=tmp_path / "nowhere")


def test_checkpoint_reproduces_predictions(tmp_path):
    trainer = Trainer(_settings(tmp_path, steps=2))
    trainer.train()
    card = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert card["training"]["steps"] == 2 and card["training"]["data"] == "synthetic:0:8"
    assert card["config"]["name"] == "tiny"

    loaded = Grounder.from_pretrained(str(tmp_path / "run" / "checkpoint.safetensors"))
    samples = list(SyntheticDataset(1_000_000, 3, prompt_kinds=("caption",)))
    trainer.model.eval()
    want = trainer.grounder.ground([trainer.grounder.prepare(grounding_input(s)) for s in samples])
    got = loaded.ground([loaded.prepare(grounding_input(s)) for s in samples])
    for w, g in zip(want, got, strict=True):
        np.testing.assert_allclose(g.center, w.center, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(g.size, w.size, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(g.rotation, w.rotation, atol=1e-4)
    # The trained weights differ from the random init the config would give.
    fresh = Grounder.from_pretrained("tiny")
    other = fresh.ground([fresh.prepare(grounding_input(samples[0]))])[0]
    assert not np.allclose(other.center, got[0].center, atol=1e-4)


def test_missing_checkpoint_is_refused(tmp_path):
    with pytest.raises((FileNotFoundError, ValueError)):
        Grounder.from_pretrained(str(tmp_path / "nothing.safetensors"))


def test_optimizer_state_round_trips_without_pickles():
    p = torch.nn.Parameter(torch.randn(3, 2))
    opt = torch.optim.AdamW([p], lr=0.1)
    p.grad = torch.ones_like(p)
    opt.step()
    tensors, meta = optimizer_to_safetensors(opt)
    json.dumps(meta)  # JSON-ready
    q = torch.nn.Parameter(p.detach().clone())
    opt2 = torch.optim.AdamW([q], lr=0.5)
    optimizer_from_safetensors(opt2, tensors, meta)
    torch.testing.assert_close(opt2.state[q]["exp_avg"], opt.state[p]["exp_avg"])
    assert opt2.param_groups[0]["lr"] == 0.1
    with pytest.raises(ValueError, match="shape"):
        optimizer_from_safetensors(opt2, {"state.0.exp_avg": torch.zeros(5, 5)}, meta)


def test_sampler_resumes_mid_stream():
    whole = list(islice(iter(ResumableSampler(5, seed=3)), 17))
    assert sorted(whole[:5]) == list(range(5)) and sorted(whole[5:10]) == list(range(5))
    assert whole[:5] != whole[5:10] or whole[5:10] != whole[10:15]  # epochs reshuffle
    assert list(islice(iter(ResumableSampler(5, seed=3, start=7)), 10)) == whole[7:17]
    with pytest.raises(ValueError, match="empty"):
        ResumableSampler(0, seed=0)


def test_warmup_cosine_schedule():
    lr = WarmupCosine(1e-3, warmup=4, min_ratio=0.1)
    assert lr(0, 0.0) == pytest.approx(2.5e-4) and lr(3, 0.0) == pytest.approx(1e-3)
    assert lr(10, 0.5) == pytest.approx(1e-4 + 0.9e-3 * 0.5)
    assert lr(99, 1.0) == pytest.approx(1e-4) and lr(99, 7.0) == pytest.approx(1e-4)
    assert math.isclose(lr(50, -1.0), 1e-3)


def test_parse_overrides():
    assert parse_overrides(["depth_mode=virtual", "use_secba=false", "lora_rank=8"]) == {
        "depth_mode": "virtual",
        "use_secba": False,
        "lora_rank": 8,
    }
    assert parse_overrides(["convnext_dims=[8,16]"]) == {"convnext_dims": [8, 16]}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["depth_mode"])


def test_train_function_runs_and_records(tmp_path):
    result = train(_settings(tmp_path, steps=1, eval_data="synthetic:1000000:2"))
    assert result.steps == 1 and result.samples == 4
    card = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert card["metrics"]["caption"]["n"] == 2
    assert set(card["metrics"]["caption"]) >= {"Acc@0.25", "Acc@0.5", "DepthError"}


def test_fine_tuning_starts_from_the_checkpoint(tmp_path):
    Trainer(_settings(tmp_path / "base", steps=2)).train()
    ckpt = str(tmp_path / "base" / "run" / "checkpoint.safetensors")
    tuned = Trainer(_settings(tmp_path / "tuned", init_from=ckpt, overrides={"lora_rank": 2}))
    loaded = Grounder.from_pretrained(ckpt)
    sample = SyntheticDataset(1_000_000, 1, prompt_kinds=("box",))[0]
    tuned.model.eval()
    want = loaded.ground([loaded.prepare(grounding_input(sample))])[0]
    got = tuned.grounder.ground([tuned.grounder.prepare(grounding_input(sample))])[0]
    np.testing.assert_allclose(got.center, want.center, rtol=1e-4, atol=1e-4)
    assert tuned.grounder.config.lora_rank == 2
    with pytest.raises(FileNotFoundError):
        Trainer(_settings(tmp_path / "bad", init_from=str(tmp_path / "missing.safetensors")))


def test_turning_the_dense_heads_on_keeps_the_trained_network_and_restarts_the_heads(tmp_path):
    """`--from CKPT --set dense_heads=true`: encoder, LLM and the MLPs' hidden layers come from
    the checkpoint; the dense maps are new and the MLPs' output layers restart at a zero bias
    (they now predict a residual on the dense read-out). Then it trains."""
    Trainer(_settings(tmp_path / "base", steps=2)).train()
    ckpt = str(tmp_path / "base" / "run" / "checkpoint.safetensors")
    base = Grounder.from_pretrained(ckpt).model.state_dict()
    tuned = Trainer(
        _settings(tmp_path / "dense", init_from=ckpt, overrides={"dense_heads": True}, steps=3)
    )
    state = tuned.model.state_dict()
    assert tuned.grounder.config.dense_heads
    assert any(k.startswith("heads.dense.") for k in state)
    for key in ("encoder.convnext.stem.0.weight", "heads.heads.depth.0.weight", "projector.0.bias"):
        torch.testing.assert_close(state[key], base[key])
    for name in ("uv", "depth", "size", "rotation"):
        assert bool((state[f"heads.heads.{name}.2.bias"] == 0).all())
    result = tuned.train()
    assert math.isfinite(result.final_loss)
    card = json.loads((tmp_path / "dense" / "run" / "checkpoint.json").read_text())
    assert card["config"]["dense_heads"] is True


def test_adding_dense_context_keeps_the_function_then_trains(tmp_path):
    """`--from CKPT --set dense_context=true` over dense heads: the new input channels of the
    dense heads' first conv start at zero, so the boxes are unchanged until it trains."""
    dense = {"dense_heads": True, "dense_assign": "box"}
    Trainer(_settings(tmp_path / "base", overrides=dense, steps=2)).train()
    ckpt = str(tmp_path / "base" / "run" / "checkpoint.safetensors")
    loaded = Grounder.from_pretrained(ckpt)
    tuned = Trainer(
        _settings(tmp_path / "ctx", init_from=ckpt, overrides={"dense_context": True}, steps=3)
    )
    assert tuned.grounder.config.dense_context
    sample = SyntheticDataset(1_000_000, 1, prompt_kinds=("box",))[0]
    tuned.model.eval()
    want = loaded.ground([loaded.prepare(grounding_input(sample))])[0]
    got = tuned.grounder.ground([tuned.grounder.prepare(grounding_input(sample))])[0]
    np.testing.assert_allclose(got.center, want.center, rtol=1e-5, atol=1e-5)
    tuned.model.train()
    assert math.isfinite(tuned.train().final_loss)
    trained = Grounder.from_pretrained(tmp_path / "ctx" / "run" / "checkpoint.safetensors")
    w = trained.model.state_dict()["heads.dense.net.0.weight"]
    map_dim = loaded.model.state_dict()["heads.dense.net.0.weight"].shape[1]
    assert w.shape[1] == 2 * map_dim + 2 and bool(w[:, map_dim:].abs().sum() > 0)


def _record_in_process(args) -> None:
    from model.training.metrics import record_metrics

    checkpoint, key = args
    for i in range(5):
        record_metrics(checkpoint, f"{key}-{i}", {"n": i})


def test_concurrent_records_into_one_card_keep_every_metric(tmp_path):
    """Four processes recording into one card at once (e.g. one `eval --record` per prompt
    kind): the lock keeps every key; without it read-modify-write loses some."""
    import multiprocessing

    Trainer(_settings(tmp_path / "base", steps=1)).train()
    ckpt = str(tmp_path / "base" / "run" / "checkpoint.safetensors")
    keys = ["caption", "box", "point", "vqa"]
    with multiprocessing.get_context("fork").Pool(4) as pool:
        pool.map(_record_in_process, [(ckpt, k) for k in keys])
    card = json.loads((tmp_path / "base" / "run" / "checkpoint.json").read_text())
    assert {f"{k}-{i}" for k in keys for i in range(5)} <= set(card["metrics"])
    Grounder.from_pretrained(ckpt)  # the card still matches its weights
