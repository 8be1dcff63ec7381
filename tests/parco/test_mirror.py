"""Mirror coupling of the two arms (``parco.mirror``, the sampler's ``Coupling``): which prompts are paired, the
count table and its kernel against a direct count, the checkpoint round trip of ``parco train mirror``, and the
sampler's paired draws (off = bit for bit the plain sampler; a very strong permutation kernel = exact mirror pairs in
the coupled rows only)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

import parco_train_synth as synth
from parco.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from parco.cli import main as cli
from parco.config import VQConfig
from parco.errors import ParcoError
from parco.mirror import PAIRS, build_table, count_codes, coupling, kernel, mirror_pairs, pairs_of, table_key
from parco.model_zoo import PromptError, Sampling
from parco.sampling import Coupling, sample
from parco.text import arms_mirrored
from parco.train.source import load_split
from parco.train.tokenize import tokenize_clip
from parco.vqvae import ParCoVQVAE
from test_model_sampling import COND, model  # noqa: F401  (the sharp-logit tiny model fixture)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.parametrize("text, paired", [
    ("a man waves with both hands while walking backwards.", True),
    ("a person claps", True),
    ("the person walks forward and swings his arms", True),
    ("a man kicks with his right leg while waving both hands", True),     # a leg clause does not count
    ("a person raises the left arm, then claps", False),                   # one arm named: not paired
    ("a person waves with the right hand", False),
    ("a person walks forward", False),                                     # no arm clause
])
def test_paired_prompts_are_those_whose_every_arm_clause_names_both_arms(text, paired):
    assert arms_mirrored(text) is paired


def test_counts_pair_each_clip_with_its_mirror_both_ways_round():
    parts = ("Root", "R_Leg", "L_Leg", "Backbone", "R_Arm", "L_Arm")
    rng = np.random.default_rng(0)
    codes = {n: rng.integers(0, 8, (6, 5)) for n in ("000001", "M000001", "000002", "M000003")}
    assert mirror_pairs(codes) == [("000001", "M000001")]           # 000002 and M000003 have no counterpart
    c = count_codes(codes, parts, 8)[table_key("R_Arm", "L_Arm")]
    ref = np.zeros((8, 8), np.int64)
    x, m = codes["000001"], codes["M000001"]
    for t in range(5):
        ref[x[4, t], m[5, t]] += 1       # the clip's right arm with its mirror's left arm
        ref[m[4, t], x[5, t]] += 1       # and the mirror's right arm with the clip's left arm
    assert np.array_equal(c, ref) and c.sum() == 10


def test_kernel_averages_the_two_conditional_frequencies():
    c = np.array([[3, 1, 0], [0, 0, 0], [0, 2, 2]])
    w = kernel(c).numpy()
    rows = c / np.maximum(c.sum(1, keepdims=True), 1)
    cols = c / np.maximum(c.sum(0, keepdims=True), 1)
    np.testing.assert_allclose(w, 0.5 * (rows + cols), rtol=1e-6)
    assert w.dtype == np.float32 and np.all(w[1] == 0)               # a code never seen: no pull


def _mirrored_dataset(tmp_path):
    """The synthetic dataset with every train clip also present as its mirror image M + NAME (here: the same
    features, which is all the count needs)."""
    data = synth.make_dataset(tmp_path / "ds", n=12)
    names = (data / "train.txt").read_text().split()
    for n in names:
        shutil.copy(data / "new_joint_vecs" / f"{n}.npy", data / "new_joint_vecs" / f"M{n}.npy")
        shutil.copy(data / "texts" / f"{n}.txt", data / "texts" / f"M{n}.txt")
    (data / "train.txt").write_text("\n".join(names + [f"M{n}" for n in names]) + "\n")
    return data, names


def _tiny_checkpoint(path, data):
    torch.manual_seed(0)
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d").eval()
    mean, std = np.load(data / "Mean.npy"), np.load(data / "Std.npy")
    return save_checkpoint(path, Checkpoint("humanml3d", vqvae=vq, mean=mean, std=np.maximum(std, 1e-3)))


def test_parco_train_mirror_stores_the_count_of_the_codes_and_keeps_the_weights(tmp_path, capsys):
    data, names = _mirrored_dataset(tmp_path)
    ck = _tiny_checkpoint(tmp_path / "ck", data)
    before = load_checkpoint(ck)
    assert cli(["train", "mirror", "--data", str(data), "--checkpoint", str(ck), "--out", str(tmp_path / "out"),
                "--no-progress"]) == 0
    assert f"mirror table of {len(names)} clip pairs" in capsys.readouterr().out
    after = load_checkpoint(tmp_path / "out")
    table = after.extra_tensors[table_key(*PAIRS[0])]
    # reference: every clip encoded alone from frame 0
    clips = {c.name: c.features for c in load_split(data, "train").clips}
    vq = before.vqvae
    codes = {n: tokenize_clip(vq, f, before.mean, before.std, "humanml3d", "six", 0) for n, f in clips.items()}
    ref = count_codes(codes, vq.part_names, vq.cfg.codebook_size)[table_key(*PAIRS[0])]
    assert np.array_equal(table.numpy(), ref) and table.shape == (64, 64)
    for a, b in zip(before.vqvae.state_dict().values(), after.vqvae.state_dict().values()):
        assert torch.equal(a, b)
    assert after.extra["mirror_table"]["clip_pairs"] == len(names)
    ((ia, ib, w),) = pairs_of(after.extra_tensors, vq.part_names)
    assert (vq.part_names[ia], vq.part_names[ib]) == PAIRS[0] and torch.equal(w, kernel(ref))


def test_a_float16_checkpoint_is_saved_with_its_table_still_float16(tmp_path):
    from parco.checkpoint import stored_half

    data, _ = _mirrored_dataset(tmp_path)
    ck = _tiny_checkpoint(tmp_path / "ck", data)
    save_checkpoint(ck, load_checkpoint(ck), half=("vqvae",))
    build_table(data, ck, tmp_path / "out", progress=False)
    assert stored_half(tmp_path / "out") == ("vqvae",) and table_key(*PAIRS[0]) in load_checkpoint(
        tmp_path / "out").extra_tensors


def test_a_dataset_without_mirrored_clips_is_a_one_line_error(tmp_path):
    data = synth.make_dataset(tmp_path / "ds", n=8)
    ck = _tiny_checkpoint(tmp_path / "ck", data)
    with pytest.raises(ParcoError, match="no clip has its mirror image"):
        build_table(data, ck, progress=False)
    assert not load_checkpoint(ck).extra_tensors and not (ck / "extra.safetensors").exists()   # nothing written


def _permutation_kernel(k, seed=0):
    perm = torch.randperm(k, generator=torch.Generator().manual_seed(seed))
    w = torch.zeros(k, k)
    w[torch.arange(k), perm] = 1.0
    return perm, w


def test_no_coupled_rows_or_scale_zero_draw_exactly_the_plain_sampler(model):
    cond = torch.randn(4, COND, generator=torch.Generator().manual_seed(2))
    _, w = _permutation_kernel(model.cfg.codebook_size)
    names = model.part_names
    pairs = ((names.index("R_Arm"), names.index("L_Arm"), w),)
    plain = sample(model, cond, greedy=False, top_k=5, stop="mean", generator=torch.Generator().manual_seed(7))
    for c in (Coupling(torch.zeros(4, dtype=torch.bool), pairs, 50.0), Coupling(torch.ones(4, dtype=torch.bool),
                                                                              pairs, 0.0)):
        res = sample(model, cond, greedy=False, top_k=5, stop="mean", generator=torch.Generator().manual_seed(7),
                     coupling=c)
        assert torch.equal(res.tokens, plain.tokens) and torch.equal(res.lengths, plain.lengths)


@pytest.mark.parametrize("stop", ["mean", "any"])
def test_a_strong_permutation_kernel_draws_mirror_pairs_in_the_coupled_rows_only(model, stop):
    k = model.cfg.codebook_size
    perm, w = _permutation_kernel(k)
    names = model.part_names
    a, b = names.index("R_Arm"), names.index("L_Arm")
    rows = torch.tensor([True, False, True, False, True, False])
    cond = torch.randn(6, COND, generator=torch.Generator().manual_seed(5))
    # every id a candidate (top-k = K + 1), so each part's mirror code is always among them
    res = sample(model, cond, greedy=False, top_k=k + 1, stop=stop, min_tokens=6, max_tokens=12,
                 generator=torch.Generator().manual_seed(3), coupling=Coupling(rows, ((a, b, w),), 1e9))
    for r in range(6):
        n = int(res.lengths[r])
        ta, tb = res.tokens[r, a, :n], res.tokens[r, b, :n]
        assert n >= 6
        mirrored = torch.equal(perm[ta], tb)
        assert mirrored is bool(rows[r]), f"row {r}: paired {bool(rows[r])}, mirror pairs {mirrored}"


def test_paired_draws_follow_the_product_of_the_two_parts_and_the_kernel(model):
    """One step, many rows of one condition: the pair's joint frequencies against p_a p_b (1 + s W) over top-k."""
    k = model.cfg.codebook_size
    names = model.part_names
    a, b = names.index("R_Arm"), names.index("L_Arm")
    w = torch.rand(k, k, generator=torch.Generator().manual_seed(1))
    n, scale, top = 6000, 3.0, 3
    cond = torch.randn(1, COND, generator=torch.Generator().manual_seed(8)).expand(n, COND).contiguous()
    res = sample(model, cond, greedy=False, top_k=top, stop="mean", min_tokens=1, max_tokens=1, return_logits=True,
                 generator=torch.Generator().manual_seed(4), coupling=Coupling(torch.ones(n, dtype=torch.bool),
                                                                                ((a, b, w),), scale))
    logits = res.logits[0, :, 0]
    va, ia = torch.topk(logits[a, :k], top)
    vb, ib = torch.topk(logits[b, :k], top)
    expect = torch.softmax(va, 0)[:, None] * torch.softmax(vb, 0)[None, :] * (1 + scale * w[ia][:, ib])
    expect = expect / expect.sum()
    at_a, at_b = torch.full((k + 2,), -1), torch.full((k + 2,), -1)     # id -> its place among the candidates
    at_a[ia], at_b[ib] = torch.arange(top), torch.arange(top)
    x, y = at_a[res.tokens[:, a, 0]], at_b[res.tokens[:, b, 0]]
    assert bool((x >= 0).all() and (y >= 0).all())                      # only top-k candidates are drawn
    seen = torch.bincount(x * top + y, minlength=top * top).reshape(top, top).float()
    torch.testing.assert_close(seen / n, expect, atol=0.025, rtol=0)    # about 4 standard errors at n = 6 000


def test_bad_couplings_are_refused(model):
    k = model.cfg.codebook_size
    cond = torch.zeros(2, COND)
    good = (4, 5, torch.zeros(k, k))
    rows = torch.ones(2, dtype=torch.bool)
    for bad, needle in ((Coupling(torch.ones(3, dtype=torch.bool), (good,), 1.0), "rows"),
                        (Coupling(torch.ones(2), (good,), 1.0), "rows"),
                        (Coupling(rows, ((4, 4, torch.zeros(k, k)),), 1.0), "two different parts"),
                        (Coupling(rows, ((4, 5, torch.zeros(k, k + 1)),), 1.0), "kernel"),
                        (Coupling(rows, ((4, 5, -torch.ones(k, k)),), 1.0), "kernel"),
                        (Coupling(rows, (good,), float("nan")), "scale")):
        with pytest.raises(ValueError, match=needle):
            sample(model, cond, greedy=False, coupling=bad)
    with pytest.raises(ValueError, match="categorical"):
        sample(model, cond, greedy=True, coupling=Coupling(rows, (good,), 1.0))


class _Enc:
    dim = COND

    def encode(self, texts):
        return torch.ones(len(texts), COND)


def test_sampling_builds_the_coupling_of_the_paired_prompts_only():
    pairs = ((4, 5, torch.zeros(64, 64)),)
    texts = ["a person claps", "a person waves with the right hand", "someone waves both hands"]
    out = Sampling(mirror=10.0).conditions(_Enc(), texts, repeat=2, pairs=pairs)
    assert out["coupling"].rows.tolist() == [True, True, False, False, True, True] and out["coupling"].scale == 10.0
    assert Sampling(mirror=0.0).conditions(_Enc(), texts, pairs=pairs)["coupling"] is None
    assert Sampling(mirror=10.0, greedy=True).conditions(_Enc(), texts, pairs=pairs)["coupling"] is None
    assert coupling(pairs, texts[1:2], 10.0) is None                       # nothing to pair
    with pytest.raises(PromptError, match="parco train mirror"):          # a checkpoint without a table
        Sampling(mirror=10.0).conditions(_Enc(), texts)
    with pytest.raises(PromptError, match="--mirror-arms"):
        Sampling(mirror=-1.0)


def test_the_recommended_scale_is_used_unless_told_and_never_by_the_official_protocol():
    extra = {"mirror": 200.0, "mirror_table": {"clip_pairs": 3}}
    assert Sampling().resolve(extra).mirror == 200.0
    assert Sampling().resolve(extra, official=True).mirror == 0.0
    assert Sampling(mirror=0.0).resolve(extra).mirror == 0.0
    assert "mirror arms 200" in Sampling().resolve(extra).label()
    assert "mirror" not in Sampling(greedy=True).resolve(extra).label()
    with pytest.raises(PromptError, match='"mirror"'):
        Sampling().resolve({"mirror": -3})
    # a checkpoint without a table (config.json alone says so: parco run checks it before its run directory exists)
    for how, extra in ((Sampling(mirror=5.0), {}), (Sampling(), {"mirror": 5.0})):
        with pytest.raises(PromptError, match="parco train mirror") as info:
            how.resolve(extra, "ck")
        assert "\n" not in str(info.value)
    assert Sampling(mirror=0.0).resolve({}).mirror == 0.0


def test_the_embedded_model_moves_both_arms_as_mirror_images_with_the_coupling_only():
    """The measured effect (docs/results.md, "Session 17"): on a 'both hands' prompt the wrists of the coupled samples
    move as mirror images far more closely than those of the same model without the coupling ('a person waves with
    both hands', 'a person claps': 0.82 / 0.70 without, 0.97 / 0.99 with)."""
    from parco.mirror import wrist_mirror_corr
    from parco.model_zoo import DEFAULT_DIR, load_default

    if not (DEFAULT_DIR / "extra.safetensors").is_file():
        pytest.skip("the embedded checkpoint has no mirror table")
    model = load_default()
    assert model.sampling().mirror > 0 and model.pairs
    text = "a man raises both arms"          # measured here: median 0.68 without, 0.99 with
    corr = {s: np.median([wrist_mirror_corr(m.features) for m in model.generate_batch(
        text, 16, seed=0, sampling=Sampling(mirror=s))]) for s in (0.0, model.sampling().mirror)}
    assert corr[model.sampling().mirror] > 0.9 and corr[model.sampling().mirror] > corr[0.0] + 0.15, corr
