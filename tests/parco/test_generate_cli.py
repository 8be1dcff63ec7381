"""``parco generate`` and ``parco.model_zoo`` on a small random-weight checkpoint built in the
test (no training needed), plus the embedded default model when it is shipped."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from parco.cli import main as cli
from parco.config import TransformerConfig, VQConfig
from parco.contract import load_npz
from parco.model_zoo import DEFAULT_DIR, PromptError, Sampling, clean_prompt, load_checkpoint, load_default
from parco.motion import HumanMotion
from parco.skeleton import PARTS
from parco.text import MiniLMEncoder
from parco.train.ckpt import save_bundle
from parco.transformer import ParCoTransformer
from parco.vqvae import ParCoVQVAE

PROMPT = "a person waves with the right hand"


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    torch.manual_seed(0)
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    for m in vq.parts.values():  # a non-trivial codebook so decoded motions differ between tokens
        m.quantizer.codebook.normal_(0, 1)
    enc = MiniLMEncoder(side="slots")
    trans = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=enc.dim))
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("ckpt") / "model"
    save_bundle(path, vq=vq, transformer=trans, mean=rng.normal(0, 0.01, 263).astype(np.float32),
                std=np.full(263, 0.01, np.float32), text_encoder=enc.spec, meta={"note": "random weights"})
    return path


def _run(capsys, *argv):
    rc = cli(["generate", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_generate_writes_motion_with_requested_length(ckpt_dir, tmp_path, capsys):
    out = tmp_path / "m.npz"
    rc, stdout, err = _run(capsys, PROMPT, "-o", str(out), "--checkpoint", str(ckpt_dir), "--seed", "3",
                           "--length", "3")
    assert rc == 0, err
    m = HumanMotion.load(out)
    assert m.joints.shape == (60, 22, 3) and m.fps == 20.0 and m.skeleton == "smpl22"
    assert m.text == PROMPT and m.features.shape == (60, 263) and np.isfinite(m.joints).all()
    assert "seed 3" in stdout and "timing:" in err and "sample" in err


def test_seed_reproducible_and_greedy_tokens_saved(ckpt_dir, tmp_path, capsys):
    paths = [tmp_path / f"{i}.npz" for i in range(3)]
    for p, seed in zip(paths, ("7", "7", "8")):
        assert _run(capsys, PROMPT, "-o", str(p), "--checkpoint", str(ckpt_dir), "--seed", seed, "--length", "2")[0] == 0
    a, b, c = (HumanMotion.load(p).joints for p in paths)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    toks = tmp_path / "t.npz"
    rc, *_ = _run(capsys, PROMPT, "-o", str(tmp_path / "g.npz"), "--checkpoint", str(ckpt_dir), "--greedy",
                  "--length", "2", "--save-tokens", str(toks))
    assert rc == 0
    data = load_npz(toks, "ParcoSampleTokens/1")
    assert [str(p) for p in data["parts"]] == [p.value for p in PARTS]
    assert all(data[p.value].shape == (10,) for p in PARTS) and int(data["length"]) == 10
    greedy = load_checkpoint(ckpt_dir).generate_full(PROMPT, length_s=2.0, sampling=Sampling(greedy=True))
    assert all(np.array_equal(greedy.tokens[p.value], data[p.value]) for p in PARTS)


def test_text_feature_replaces_encoder(ckpt_dir, tmp_path, capsys):
    model = load_checkpoint(ckpt_dir)
    feat = tmp_path / "feat.npy"
    np.save(feat, model.condition(PROMPT)[0].numpy())
    rc, _, err = _run(capsys, "ignored", "-o", str(tmp_path / "f.npz"), "--checkpoint", str(ckpt_dir),
                      "--text-feature", str(feat), "--greedy", "--length", "2", "--save-tokens", str(tmp_path / "f_t.npz"))
    assert rc == 0, err
    ref = model.generate_full(PROMPT, length_s=2.0, sampling=Sampling(greedy=True)).tokens
    got = load_npz(tmp_path / "f_t.npz", "ParcoSampleTokens/1")
    assert all(np.array_equal(ref[p.value], got[p.value]) for p in PARTS)
    np.save(feat, np.zeros(10, np.float32))
    rc, _, err = _run(capsys, "x", "-o", str(tmp_path / "f2.npz"), "--checkpoint", str(ckpt_dir),
                      "--text-feature", str(feat))
    dim = model.condition(PROMPT).shape[1]
    assert rc == 2 and f"expects {dim}" in err and len(err.strip().splitlines()) == 1


def test_side_contrast_needs_the_prompt_and_the_summary_says_what_was_used(ckpt_dir, tmp_path, capsys):
    """With the prompt the side contrast changes the greedy tokens of a prompt that names a side and is named; a
    precomputed condition has no prompt to mirror, so it samples without it and the summary does not claim it."""
    model = load_checkpoint(ckpt_dir)
    feat = tmp_path / "feat.npy"
    np.save(feat, model.condition(PROMPT)[0].numpy())
    runs = {}
    for name, extra in (("plain", []), ("contrast", ["--side-contrast", "4"]),
                        ("feature", ["--side-contrast", "4", "--text-feature", str(feat)])):
        rc, out, err = _run(capsys, PROMPT, "-o", str(tmp_path / f"{name}.npz"), "--checkpoint", str(ckpt_dir),
                            "--greedy", "--length", "2", "--save-tokens", str(tmp_path / f"{name}_t.npz"), *extra)
        assert rc == 0, err
        runs[name] = (out, load_npz(tmp_path / f"{name}_t.npz", "ParcoSampleTokens/1"))
    same = lambda a, b: all(np.array_equal(runs[a][1][p.value], runs[b][1][p.value]) for p in PARTS)  # noqa: E731
    assert "side contrast 4" in runs["contrast"][0] and "side contrast 4" in HumanMotion.load(
        tmp_path / "contrast.npz").source
    assert not same("plain", "contrast")
    assert same("plain", "feature") and "side contrast" not in runs["feature"][0]


@pytest.mark.parametrize("text, extra, needle", [
    ("", [], "empty"), ("   \t ", [], "empty"), ("walk \udcff\udcfe", [], "UTF-8"),
    (PROMPT, ["--length", "0.5"], "outside 1-10 s"), (PROMPT, ["--length", "11"], "outside 1-10 s"),
    (PROMPT, ["--length", "nan"], "outside 1-10 s"),
    (PROMPT, ["--guidance", "2"], "--cond-drop"), (PROMPT, ["--guidance", "-1"], "--guidance"),
])
def test_bad_input_is_one_line_error(ckpt_dir, tmp_path, capsys, text, extra, needle):
    out = tmp_path / "bad.npz"
    rc, _, err = _run(capsys, text, "-o", str(out), "--checkpoint", str(ckpt_dir), *extra)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_long_and_non_english_prompts_are_accepted(ckpt_dir, tmp_path, capsys):
    rc, _, err = _run(capsys, "walk " * 2000, "-o", str(tmp_path / "long.npz"), "--checkpoint", str(ckpt_dir),
                      "--length", "1")
    assert rc == 0 and "warning: prompt has 9999 characters" in err
    assert len(HumanMotion.load(tmp_path / "long.npz").text) <= 1000
    rc, _, err = _run(capsys, "人が右手を振る", "-o", str(tmp_path / "ja.npz"), "--checkpoint", str(ckpt_dir),
                      "--length", "1")
    assert rc == 0, err


def test_candidates_keep_the_best_text_match_of_one_batch(ckpt_dir, tmp_path, capsys):
    from parco.model_zoo import load_default
    from parco.pipeline import candidate_match

    out = tmp_path / "c.npz"
    rc, stdout, err = _run(capsys, PROMPT, "-o", str(out), "--seed", "4", "--length", "2", "--candidates", "3",
                           "--stop", "mean")
    assert rc == 0, err
    assert "candidate" in stdout and "of 3" in stdout and "rank" in err
    pool = load_default().generate_batch(PROMPT, 3, seed=4, length_s=2.0, sampling=Sampling(stop="mean"))
    match = candidate_match(PROMPT, pool)
    best = int(np.argmax(match))
    assert f"candidate {best} of 3" in stdout
    np.testing.assert_allclose(HumanMotion.load(out).joints, pool[best].joints, atol=1e-6)
    # the corpus evaluator only knows the embedded model's corpus: another checkpoint is not ranked by it
    assert candidate_match(PROMPT, pool, checkpoint=ckpt_dir) is None
    for extra in (["--candidates", "0"], ["--candidates", "2", "--greedy"], ["--candidates", "2"]):
        rc, _, err = _run(capsys, PROMPT, "-o", str(tmp_path / "bad.npz"), "--checkpoint", str(ckpt_dir), *extra)
        assert rc == 2 and "--candidates" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad.npz").exists()


def test_clean_prompt_rules():
    assert clean_prompt("  a  person\nwalks ") == ("a person walks", None)
    assert clean_prompt("a person walks".encode()) == ("a person walks", None)
    with pytest.raises(PromptError, match="UTF-8"):
        clean_prompt(b"\xff\xfe walks")
    text, warning = clean_prompt("x" * 5000)
    assert len(text) == 1000 and "5000" in warning


def test_missing_checkpoint_dir_is_one_line_error(tmp_path, capsys):
    rc, _, err = _run(capsys, PROMPT, "-o", str(tmp_path / "m.npz"), "--checkpoint", str(tmp_path / "nope"))
    assert rc == 2 and "config.json" in err and len(err.strip().splitlines()) == 1


@pytest.mark.skipif(not (DEFAULT_DIR / "config.json").is_file(), reason="embedded checkpoint not built yet")
def test_embedded_default_model_generates_offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    size = sum(f.stat().st_size for f in DEFAULT_DIR.iterdir())
    assert size <= 25 * 2 ** 20
    model = load_default()
    m = model.generate("a person waves with the left hand", seed=0, length_s=4.0)
    assert m.joints.shape == (80, 22, 3) and np.isfinite(m.joints).all()
    assert np.array_equal(m.joints, model.generate("a person waves with the left hand", seed=0, length_s=4.0).joints)
    free = model.generate("a person walks forward", seed=1)
    assert 1 <= free.n_frames <= 200
