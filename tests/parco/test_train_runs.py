"""Short real training runs (tiny presets, synthetic HumanML3D-layout data): the VQ and
t2m losses fall, checkpoints load with their configs, resume repeats an uninterrupted
run exactly, the CLI reports bad input in one line, DDP runs under torchrun (gloo)."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import parco_train_synth as synth
from parco.cli import main as cli
from parco.train.ckpt import load_bundle
from parco.train.t2m import T2MTrainConfig, train_t2m
from parco.train.tokenize import load_tokens
from parco.train.vq import VQTrainConfig, train_vq


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    data = synth.make_dataset(root / "ds", n=40)
    run = synth.train_all(root, data, vq_iters=40, t2m_iters=40)
    return root, data, run


def test_vq_validation_loss_falls(trained):
    root, _, _ = trained
    val = _rows(root / "vq" / "val.csv")
    assert int(val[0]["step"]) == 0 and int(val[-1]["step"]) == 50  # before training, after warm-up + 40
    assert float(val[-1]["val_recon"]) < 0.8 * float(val[0]["val_recon"])
    train = _rows(root / "vq" / "train.csv")
    assert len(train) == 5 and {"lr", "total", "recon", "vel", "commit"} <= set(train[0])


def test_tokens_cover_train_and_val_with_rate_4(trained):
    root, data, _ = trained
    toks = load_tokens(root / "tok" / "tokens_train.npz")
    assert len(toks) == 32
    for name, codes in toks.items():
        frames = len(torch.from_numpy(__import__("numpy").load(data / "new_joint_vecs" / f"{name}.npy")))
        assert codes.shape[0] == 6 and frames // 4 - 1 <= codes.shape[1] <= frames // 4
        assert codes.min() >= 0 and codes.max() < 64  # tiny preset: 64 codes


def test_t2m_validation_improves_and_checkpoint_is_complete(trained):
    _, _, run = trained
    val = _rows(run / "val.csv")
    assert float(val[-1]["val_loss"]) < float(val[0]["val_loss"]) - 2.0
    assert float(val[-1]["val_acc"]) > float(val[0]["val_acc"]) + 0.1
    assert {"val_greedy_acc", "val_len_err"} <= set(val[0])
    bundle = load_bundle(run / "best")
    assert bundle.transformer is not None and bundle.transformer.cfg.cond_dim == 390
    assert bundle.text_encoder == {"kind": "minilm", "side": True}
    assert bundle.mean.shape == (263,) and bundle.vqvae.cfg.codebook_size == 64
    assert bundle.transformer.cfg.codebook_size == bundle.vqvae.cfg.codebook_size


def _t2m_cfg(root: Path, data: Path, out: str, iters: int) -> T2MTrainConfig:
    return T2MTrainConfig(data=str(data), vq=str(root / "vq" / "last"), tokens=str(root / "tok"),
                          out=str(root / out), preset="tiny", batch=8, lr=1e-3, iters=iters, milestones=(15,),
                          val_every=10, log_every=5, val_samples=2, threads=1, progress=False)


def test_t2m_resume_repeats_uninterrupted_run(trained):
    root, data, _ = trained
    straight = train_t2m(_t2m_cfg(root, data, "straight", 20))
    train_t2m(_t2m_cfg(root, data, "resumed", 10))
    resumed = train_t2m(_t2m_cfg(root, data, "resumed", 20), resume=True)
    a = load_bundle(straight / "last").transformer.state_dict()
    b = load_bundle(resumed / "last").transformer.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["step"] for r in _rows(resumed / "val.csv")] == ["0", "10", "20"]
    assert [r["step"] for r in _rows(resumed / "train.csv")] == [r["step"] for r in _rows(straight / "train.csv")]


def _straight_resumed_plain(root: Path, data: Path, tag: str, **change):
    """Three 20-step runs: straight and resumed after 10 steps (both with ``change``), and plain (without it); their
    run directories and last weights."""
    cfg = lambda name, iters: T2MTrainConfig(**{**_t2m_cfg(root, data, name, iters).__dict__, **change})  # noqa: E731
    runs = [train_t2m(cfg(f"{tag}_straight", 20))]
    train_t2m(cfg(f"{tag}_resumed", 10))
    runs += [train_t2m(cfg(f"{tag}_resumed", 20), resume=True), train_t2m(_t2m_cfg(root, data, f"{tag}_plain", 20))]
    return runs, [load_bundle(r / "last").transformer.state_dict() for r in runs]


def test_t2m_token_weighted_draws_resume_exactly_and_change_the_batches(trained):
    root, data, _ = trained
    (straight, _, _), (a, b, u) = _straight_resumed_plain(root, data, "tw", sample_weight="tokens")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], u[k]) for k in a)
    assert '"sample_weight": "tokens"' in (straight / "train_config.json").read_text()


def test_t2m_fine_tune_from_a_checkpoint_with_null_conditions(trained):
    """--init starts from the checkpoint's weights (its step-0 validation is the source's last one); the run
    records its --cond-drop so that guidance can be allowed; another model config is refused."""
    from parco.errors import ContractError

    root, data, _ = trained
    source = train_t2m(_t2m_cfg(root, data, "ft_source", 20))
    cfg = _t2m_cfg(root, data, "ft", 10)
    tuned = train_t2m(T2MTrainConfig(**{**cfg.__dict__, "init": str(source / "last"), "cond_drop": 0.5}))
    assert _rows(tuned / "val.csv")[0]["val_loss"] == _rows(source / "val.csv")[-1]["val_loss"]
    assert load_bundle(tuned / "last").extra["cond_drop"] == 0.5
    assert load_bundle(source / "last").extra["cond_drop"] == 0.0
    other = _t2m_cfg(root, data, "ft_other", 10)
    with pytest.raises(ContractError, match="n_layers"):
        train_t2m(T2MTrainConfig(**{**other.__dict__, "init": str(source / "last"), "overrides": ("n_layers=1",)}))
    nodrop = train_t2m(T2MTrainConfig(**{**_t2m_cfg(root, data, "ft_nodrop", 10).__dict__, "init": str(source / "last"),
                                         "overrides": ("dropout=0",)}))   # dropout holds no weights: allowed
    assert _rows(nodrop / "val.csv")[0]["val_loss"] == _rows(source / "val.csv")[-1]["val_loss"]
    assert load_bundle(nodrop / "last").transformer.cfg.dropout == 0


def test_t2m_fine_tune_deepens_a_checkpoint_with_identity_layers(trained):
    """--init into a model with more layers: the source's layers are copied and the new ones start as the identity,
    so the deeper model's step-0 validation is the source's last one (to the LayerNorm eps); then it trains."""
    root, data, _ = trained
    source = train_t2m(_t2m_cfg(root, data, "dp_source", 20))
    cfg = _t2m_cfg(root, data, "dp", 10)
    deep = train_t2m(T2MTrainConfig(**{**cfg.__dict__, "init": str(source / "last"), "overrides": ("n_layers=5",)}))
    start, end = _rows(deep / "val.csv")[0], _rows(deep / "val.csv")[-1]
    assert float(start["val_loss"]) == pytest.approx(float(_rows(source / "val.csv")[-1]["val_loss"]), rel=1e-4)
    assert load_bundle(deep / "last").transformer.cfg.n_layers == 5
    assert start["val_loss"] != end["val_loss"]


def test_t2m_fine_tune_widens_a_checkpoint_to_phase_slots(trained):
    """--init from a run without phase slots: its condition is a prefix of the new one, the new columns start
    at zero, so the widened model's step-0 validation is exactly the source's; narrowing is refused."""
    from parco.errors import ContractError

    root, data, _ = trained
    source = train_t2m(_t2m_cfg(root, data, "ph_source", 20))
    cfg = _t2m_cfg(root, data, "ph", 10)
    tuned = train_t2m(T2MTrainConfig(**{**cfg.__dict__, "init": str(source / "last"), "phases": 2}))
    assert _rows(tuned / "val.csv")[0]["val_loss"] == _rows(source / "val.csv")[-1]["val_loss"]
    bundle = load_bundle(tuned / "last")
    assert bundle.text_encoder == load_bundle(source / "last").text_encoder | {"phases": 2}
    assert bundle.transformer.cfg.cond_dim == load_bundle(source / "last").transformer.cfg.cond_dim + 2 * 384
    back = _t2m_cfg(root, data, "ph_back", 10)
    with pytest.raises(ContractError, match="text encoder .*--phases"):
        train_t2m(T2MTrainConfig(**{**back.__dict__, "init": str(tuned / "last")}))
    with pytest.raises(ContractError, match="text encoder"):   # 2 -> 3 slots is no prefix (the last slot averages)
        train_t2m(T2MTrainConfig(**{**back.__dict__, "init": str(tuned / "last"), "phases": 3}))
    both = train_t2m(T2MTrainConfig(**{**back.__dict__, "init": str(tuned / "last"), "phases": 2,
                                       "bilateral": True}))   # same layout: the weights are copied as they are
    assert load_bundle(both / "last").text_encoder == bundle.text_encoder | {"bilateral": True}


def test_resume_drops_log_rows_written_after_the_saved_state(trained):
    """A run stopped between two saves has logged steps that the resumed run does again."""
    root, data, _ = trained
    train_t2m(_t2m_cfg(root, data, "stopped", 10))
    with (root / "stopped" / "train.csv").open("a", newline="") as f:   # what steps 11..15 had logged
        csv.writer(f).writerow(["15", "0.001", "9.9", "0.1"])
    resumed = train_t2m(_t2m_cfg(root, data, "stopped", 20), resume=True)
    steps = [int(r["step"]) for r in _rows(resumed / "train.csv")]
    assert steps == [5, 10, 15, 20] and float(_rows(resumed / "train.csv")[2]["loss"]) != 9.9


def test_vq_resume_restores_codebook_statistics(trained):
    root, data, _ = trained

    def cfg(out, iters):
        return VQTrainConfig(data=str(data), out=str(root / out), preset="tiny", batch=16, lr=1e-3, warmup=4,
                             iters=iters, milestones=(100,), val_every=6, val_windows=8, threads=1, progress=False)

    straight = train_vq(cfg("vq_straight", 8))
    train_vq(cfg("vq_resumed", 2))  # warm-up 4 + 2 = 6 steps, then resume to 12
    resumed = train_vq(cfg("vq_resumed", 8), resume=True)
    a = load_bundle(straight / "last", with_transformer=False).vqvae.state_dict()
    b = load_bundle(resumed / "last", with_transformer=False).vqvae.state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_vq_fine_tune_starts_from_the_checkpoint_and_refuses_another_config(trained, capsys):
    root, data, _ = trained
    source = root / "vq" / "last"

    def cfg(out, **kw):
        return VQTrainConfig(data=str(data), out=str(root / out), preset="tiny", batch=16, lr=1e-4, warmup=2,
                             iters=2, milestones=(100,), val_every=4, val_windows=32, threads=1, progress=False,
                             init=str(source), **kw)

    run = train_vq(cfg("vq_init"))
    first = _rows(run / "val.csv")[0]   # step 0: before any update, the source's exact model
    assert int(first["step"]) == 0
    assert float(first["val_recon"]) == pytest.approx(float(_rows(root / "vq" / "val.csv")[-1]["val_recon"]), rel=1e-5)
    tuned = load_bundle(run / "last", with_transformer=False)
    assert tuned.extra["init"] == str(source)
    # the code ids stay those of the source (the EMA is warm-started, not re-initialised from a batch)
    from parco.train.source import load_split
    from parco.train.vq import fixed_val_windows, to_parts

    val = load_split(str(data), "val", min_frames=64)
    parts = to_parts(fixed_val_windows(val, 16, 64, 0), val.kind, "six", "cpu")
    src = load_bundle(source, with_transformer=False).vqvae
    same = [(src.parts[p].encode(x) == tuned.vqvae.parts[p].encode(x)).float().mean().item() for p, x in parts.items()]
    assert min(same) > 0.8 and sum(same) / len(same) > 0.9, same   # re-initialised from a batch: renumbered
    rc = cli(["train", "vq", "--data", str(data), "--out", str(root / "vq_bad"), "--preset", "tiny",
              "--set", "codebook_size=32", "--iters", "1", "--threads", "1", "--no-progress", "--init", str(source)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "codebook_size" in err and "--init" in err


def test_vq_decoder_only_fine_tune_keeps_encoders_and_codebooks(trained, capsys):
    root, data, _ = trained
    source = root / "vq" / "last"
    run = train_vq(VQTrainConfig(data=str(data), out=str(root / "vq_dec"), preset="tiny", batch=16, lr=1e-3,
                                 warmup=2, iters=4, milestones=(100,), val_every=6, val_windows=8, threads=1,
                                 progress=False, init=str(source), freeze_encoder=True))
    a = load_bundle(source, with_transformer=False).vqvae.state_dict()
    b = load_bundle(run / "last", with_transformer=False).vqvae.state_dict()
    fixed = [k for k in a if ".encoder." in k or k.endswith("quantizer.codebook")]
    assert fixed and all(torch.equal(a[k], b[k]) for k in fixed)
    assert any(not torch.equal(a[k], b[k]) for k in a if ".decoder." in k)
    rc = cli(["train", "vq", "--data", str(data), "--out", str(root / "vq_dec_bad"), "--preset", "tiny",
              "--freeze-encoder"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--init" in err


def test_cli_missing_dataset_is_one_line_error(tmp_path, capsys):
    rc = cli(["train", "vq", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--preset", "tiny"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "train.txt" in err and "parco corpus build" in err


@pytest.mark.parametrize("value", ["1.0", "-0.1"])
def test_cli_cond_drop_out_of_range_is_one_line_error(tmp_path, capsys, value):
    rc = cli(["train", "t2m", "--data", str(tmp_path), "--vq", str(tmp_path), "--tokens", str(tmp_path),
              "--out", str(tmp_path / "run"), "--cond-drop", value])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--cond-drop" in err and not (tmp_path / "run").exists()


def _torchrun_two_cpu(train_args: list[str]) -> None:
    """``parco train ARGS`` under torchrun: 2 CPU processes, gloo, one thread each; must exit 0."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "parco.cli", "train", *train_args, "--device", "cpu", "--threads", "1", "--no-progress"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.slow
def test_ddp_two_cpu_processes_gloo(trained, tmp_path):
    root, data, _ = trained
    out = tmp_path / "ddp"
    _torchrun_two_cpu(["t2m", "--data", str(data), "--vq", str(root / "vq" / "last"),
                       "--tokens", str(root / "tok"), "--out", str(out), "--preset", "tiny", "--batch", "4",
                       "--iters", "6", "--val-every", "3", "--log-every", "2", "--val-samples", "2"])
    assert [r["step"] for r in _rows(out / "val.csv")] == ["0", "3", "6"]  # rank 0 writes once per event
    assert len(_rows(out / "train.csv")) == 3
    assert load_bundle(out / "last").extra["step"] == 6


def test_t2m_cpu_bf16_autocast_trains_and_resumes_exactly(trained):
    """``cpu_amp`` (``--cpu-amp``): the loss falls, a resumed run repeats the uninterrupted one bit for bit, and the
    weights differ from the float32 run's (the steps did run in bf16)."""
    root, data, _ = trained
    (straight, _, _), (a, b, f) = _straight_resumed_plain(root, data, "bf", cpu_amp=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], f[k]) for k in a)
    val = _rows(straight / "val.csv")
    assert float(val[-1]["val_loss"]) < float(val[0]["val_loss"]) - 1.0
    assert '"cpu_amp": true' in (straight / "train_config.json").read_text()


def test_t2m_self_feed_trains_and_resumes_exactly(trained):
    """``self_feed`` (``--self-feed``, scheduled sampling): the loss falls, a resumed run repeats the uninterrupted one
    bit for bit (the model's draws come from the step's generator), and the weights differ from the plain run's."""
    root, data, _ = trained
    (straight, _, _), (a, b, f) = _straight_resumed_plain(root, data, "sf", self_feed=0.5, self_feed_top_k=3)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], f[k]) for k in a)
    val = _rows(straight / "val.csv")
    assert float(val[-1]["val_loss"]) < float(val[0]["val_loss"]) - 1.0
    assert '"self_feed": 0.5' in (straight / "train_config.json").read_text()


@pytest.mark.parametrize("flag", [["--self-feed", "1.5"], ["--self-feed", "-0.1"], ["--self-feed-top-k", "-1"]])
def test_cli_self_feed_out_of_range_is_one_line_error(tmp_path, capsys, flag):
    rc = cli(["train", "t2m", "--data", str(tmp_path), "--vq", str(tmp_path), "--tokens", str(tmp_path),
              "--out", str(tmp_path / "run"), *flag])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--self-feed" in err and not (tmp_path / "run").exists()


def test_cli_cpu_amp_flag_reaches_both_trainers():
    from parco.train.cli import _fields, build_parser

    parser = build_parser("parco train")
    base = ["--data", "D", "--out", "O"]
    for stage, cls, extra in (("vq", VQTrainConfig, []), ("t2m", T2MTrainConfig, ["--vq", "V", "--tokens", "T"])):
        on, off = (parser.parse_args([stage, *base, *extra, *flag]) for flag in (["--cpu-amp"], []))
        assert _fields(cls, on)["cpu_amp"] is True and _fields(cls, off)["cpu_amp"] is False


@pytest.mark.gpu
def test_t2m_on_cuda_with_bf16_autocast(trained):
    root, data, _ = trained
    cfg = _t2m_cfg(root, data, "cuda", 10)
    run = train_t2m(T2MTrainConfig(**{**cfg.__dict__, "device": "cuda", "amp": True}))
    val = _rows(run / "val.csv")
    assert [r["step"] for r in val] == ["0", "10"] and float(val[-1]["val_loss"]) < float(val[0]["val_loss"])


@pytest.mark.slow
def test_ddp_two_cpu_processes_gloo_vq(trained, tmp_path):
    _, data, _ = trained
    out = tmp_path / "ddp_vq"
    _torchrun_two_cpu(["vq", "--data", str(data), "--out", str(out), "--preset", "tiny",
                       "--batch", "8", "--warmup", "2", "--iters", "4", "--val-every", "3"])
    assert [r["step"] for r in _rows(out / "val.csv")] == ["0", "3", "6"]


def test_batched_tokenization_matches_clip_by_clip(trained):
    import numpy as np

    from parco.train.source import load_split
    from parco.train.tokenize import encode_clips, tokenize_clip

    root, data, _ = trained
    ckpt = load_bundle(root / "vq" / "last", with_transformer=False)
    clips = [c.features for c in load_split(data, "train").clips[:12]]
    offsets = [i % 4 for i in range(len(clips))]
    batched = encode_clips(ckpt.vqvae, clips, offsets, ckpt.mean, ckpt.std, "humanml3d", batch=5)
    for feats, off, got in zip(clips, offsets, batched):
        ref = tokenize_clip(ckpt.vqvae, feats, ckpt.mean, ckpt.std, "humanml3d", "six", off)
        assert np.array_equal(ref, got)


class _Two(torch.nn.Module):
    """Two linear layers registered in either order (a model-code change that reorders parameters)."""

    def __init__(self, swap: bool):
        super().__init__()
        torch.manual_seed(0)
        a, b = torch.nn.Linear(3, 4), torch.nn.Linear(4, 2)
        for name, mod in ((("b", b), ("a", a)) if swap else (("a", a), ("b", b))):
            self.add_module(name, mod)

    def forward(self, x):
        return self.b(self.a(x))


def _stepped(model):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model(torch.ones(5, 3)).sum().backward()
    opt.step()
    return opt


def test_resume_matches_optimizer_state_by_parameter_name():
    from parco.train.run_io import _match_names, _param_names

    old = _Two(swap=False)
    opt = _stepped(old)
    data = {"optimizer": opt.state_dict(), "param_names": _param_names(old, opt)}
    new = _Two(swap=True)
    new_opt = torch.optim.AdamW(new.parameters(), lr=1e-2)
    new_opt.load_state_dict(_match_names(data, _param_names(new, new_opt), Path("state.pt")))
    for name, p in new.named_parameters():
        ref = opt.state[dict(old.named_parameters())[name]]["exp_avg"]
        assert torch.equal(new_opt.state[p]["exp_avg"], ref), name


def test_resume_refuses_a_state_of_another_layout():
    from parco.train.run_io import ResumeError, _match_names, _param_names

    old = _Two(swap=False)
    opt = _stepped(old)
    legacy = {"optimizer": opt.state_dict()}                      # no names (older runs)
    bigger = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 4), torch.nn.Linear(4, 2))
    bigger_opt = torch.optim.AdamW(bigger.parameters())
    with pytest.raises(ResumeError, match="start a new run directory"):
        _match_names(legacy, _param_names(bigger, bigger_opt), Path("state.pt"))
    named = legacy | {"param_names": _param_names(old, opt)}
    with pytest.raises(ResumeError, match="does not match"):
        _match_names(named, _param_names(bigger, bigger_opt), Path("state.pt"))


def test_train_step_benchmark_compares_both_precisions(capsys):
    """benchmarks/train_step.py on small shapes: one row per stage with both precisions' times and losses; an
    unreachable --expect-speedup makes it exit non-zero (the check can fail)."""
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "train_step.py"
    spec = importlib.util.spec_from_file_location("train_step", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    small = ["--steps", "1", "--warmup", "0", "--batch", "2", "--d-model", "32", "--layers", "1", "--heads", "4"]
    threads = torch.get_num_threads()
    try:
        assert bench.main(small) == 0
        rows = [ln.split() for ln in capsys.readouterr().out.splitlines() if ln.startswith(("t2m", "vq"))]
        assert [r[0] for r in rows] == ["t2m", "vq"]
        for r in rows:
            assert float(r[2]) > 0 and float(r[3]) > 0 and r[4].endswith("x") and float(r[7]) < 1e-2
        assert bench.main(small + ["--stage", "t2m", "--expect-speedup", "1000"]) == 1
    finally:
        torch.set_num_threads(threads)
