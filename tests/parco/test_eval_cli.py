"""``parco eval`` end to end on a synthetic dataset with a tiny random checkpoint (in-process)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from parco.cli import main as parco_main
from parco.eval.synthetic import write_synthetic_dataset


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small networks run several times faster on one thread on the shared 2-core machine."""
    from parco.eval.threads import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from parco.config import TransformerConfig, VQConfig
    from parco.train.ckpt import save_bundle
    from parco.transformer import ParCoTransformer
    from parco.vqvae import ParCoVQVAE

    tmp = tmp_path_factory.mktemp("cli")
    root = write_synthetic_dataset(tmp / "data", n_clips=140)
    torch.manual_seed(0)
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    with torch.no_grad():
        for m in vq.parts.values():
            m.quantizer.codebook.normal_()
    trans = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8))
    ckpt = save_bundle(tmp / "ckpt", vq=vq.eval(), mean=np.load(root / "Mean.npy"), std=np.load(root / "Std.npy"),
                       transformer=trans.eval(), text_encoder={"kind": "precomputed"})  # HashEncoder
    return tmp, root, ckpt


class HashEncoder:  # deterministic stand-in for MiniLM: 8 values from the text's bytes
    def encode(self, texts):
        return torch.tensor([[((sum(t.encode()) * (k + 1)) % 17) / 17.0 for k in range(8)] for t in texts])


def test_train_then_evaluate_real_and_vq(world, capsys):
    tmp, root, ckpt = world
    ev, clf = tmp / "ev.safetensors", tmp / "clf.safetensors"
    assert parco_main(["eval", "--dataset", str(root), "--train-evaluator", str(ev), "--train-classifier", str(clf),
                       "--steps", "5", "--threads", "1", "-q"]) == 0
    assert ev.is_file() and clf.is_file()
    out = tmp / "results.json"
    rc = parco_main(["eval", "--checkpoint", str(ckpt), "--dataset", str(root), "--evaluator", f"corpus:{ev}",
                     "--source", "real,vq", "--replications", "2", "--threads", "1", "-o", str(out), "-q"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "Top-1" in table and "Real motion" in table and "VQ-VAE reconstruction" in table
    res = json.loads(out.read_text())
    assert res["schema"] == "EvalResults/1"
    vq_row = res["rows"]["VQ-VAE reconstruction"]
    assert vq_row["metrics"]["fid"]["n"] == 2 and vq_row["metrics"]["fid"]["mean"] > 0
    assert len(vq_row["per_replication"]) == 2


def test_model_source_with_injected_encoder(world):
    from parco.eval.threads import torch_threads

    with torch_threads(1):
        _model_source(world)


def _model_source(world):
    from parco.eval.protocol import ProtocolConfig, evaluate
    from parco.eval.corpus_evaluator import train_corpus_evaluator
    from parco.eval.sources import CheckpointGenerator, ModelSource, load_bundle
    from parco.eval.testset import load_test_items

    tmp, root, ckpt = world
    gen = CheckpointGenerator(load_bundle(ckpt), encoder=HashEncoder(), batch=8)
    rng = np.random.default_rng(0)
    motions = gen.generate(["a person waves the left arm"] * 3, rng)
    assert all(m.ndim == 2 and m.shape[1] == 263 and len(m) % 4 == 0 for m in motions)
    assert [len(m) for m in gen.generate(["a person waves the left arm"] * 3, rng, tokens=5)] == [20] * 3
    ev, _ = train_corpus_evaluator(load_test_items(root, "train"), np.load(root / "Mean.npy"),
                                   np.load(root / "Std.npy"), steps=5, batch=16, hidden=16, emb_dim=16, word_dim=8)
    rep = evaluate(ev, load_test_items(root, "test"), ModelSource(gen),
                   ProtocolConfig(replications=1, mm_replications=1, mm_generations=3))
    assert rep.summary()["mmodality"].n == 1 and np.isfinite(rep.summary()["fid"].mean)


def _fid_breakdown():
    """benchmarks/fid_breakdown.py as a module (the benchmarks are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "fid_breakdown.py"
    spec = importlib.util.spec_from_file_location("fid_breakdown", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def ev_embed(ev, motions, batch=32):
    from parco.eval.protocol import embed_raw

    return np.concatenate([embed_raw(ev, motions[s:s + batch]) for s in range(0, len(motions), batch)])


def test_fid_breakdown_benchmark_runs_on_a_tiny_world(world):
    """benchmarks/fid_breakdown.py's run: its terms add up to its FIDs, the fixed-length row has the ground-truth
    crops' lengths, another build's row is that build's own motions, the table prints every row."""
    from parco.eval.corpus_evaluator import train_corpus_evaluator
    from parco.eval.sources import CheckpointGenerator, VQReconSource, load_bundle
    from parco.eval.testset import load_test_items

    tmp, root, ckpt = world
    bench = _fid_breakdown()
    bundle = load_bundle(ckpt)
    ev, _ = train_corpus_evaluator(load_test_items(root, "train"), np.load(root / "Mean.npy"),
                                   np.load(root / "Std.npy"), steps=3, batch=16, hidden=16, emb_dim=16, word_dim=8)
    items = load_test_items(root, "test")
    held = {it.name.split("#")[0] for it in items[::3]}           # a third of the clips "show a held-out composition"
    from parco.eval.testset import TestItem, crop_motion

    # "another build": more items than the test split, other names
    other = [TestItem(f"x{k}", it.motion, it.captions) for k, it in enumerate(items[::-1] + items[:40])]
    reps = bench.run(ev, items, VQReconSource(bundle), CheckpointGenerator(bundle, encoder=HashEncoder(), batch=8),
                     replications=1, held=held, other=(other, {o.name for o in other[::3]}, {}),
                     phases={it.name: k % 4 for k, it in enumerate(items)})
    rep = reps[0]
    assert set(rep) == {"ground truth", *bench.ROWS}
    built = rep["real (another corpus build)"]
    assert built["items"] == rep["real (second draw)"]["items"] and built["frames_corr_gt"] is None
    assert built["fid"] == pytest.approx(bench.M.fid(*(ev_embed(ev, c) for c in (
        bench.draw_items(items, np.random.default_rng(0))[2],
        bench.draw_items(other, np.random.default_rng([0, 1]))[2][:built["items"]]))), rel=1e-6)
    assert 0 < rep["ground truth"]["heldout_items"] < len(items)
    assert all(len(rep[name]["fid_heldout"]) == 2 and min(rep[name]["fid_heldout"]) >= 0 for name in bench.ROWS)
    assert bench.heldout_clips(root) == set()                       # no heldout.json: no split
    for name in bench.ROWS:
        row = rep[name]
        assert row["fid"] == pytest.approx(row["mean_term"] + row["cov_term"], rel=1e-9, abs=1e-12)
        assert len(row["fid_by_third"]) == 3 and min(row["fid_by_third"]) >= 0
    # the last third: FID of the last thirds' embeddings, as the evaluator embeds them
    gt_crops = bench.draw_items(items, np.random.default_rng(0))[2]
    assert rep[bench.ROWS[4]]["fid_by_third"][2] == pytest.approx(bench.M.fid(
        ev_embed(ev, [bench.thirds(c)[2] for c in gt_crops]),
        ev_embed(ev, [bench.thirds(c)[2] for c in bench.draw_items(other, np.random.default_rng([0, 1]))[2][
            :built["items"]]])), rel=1e-6)
    fixed = rep["generated (ground-truth length)"]
    assert fixed["frames_mean"] == pytest.approx(rep["ground truth"]["frames_mean"])
    assert fixed["frames_corr_gt"] == pytest.approx(1.0)
    assert set(fixed["features"]) == set(bench.GROUPS) and len(fixed["fid_by_length"]) == 3
    assert sum(rep["ground truth"]["tercile_sizes"]) == (len(load_test_items(root, "test")) // 32) * 32
    rng = np.random.default_rng(0)
    real = [rng.normal(size=(40, 263)) for _ in range(20)]
    same = bench.feature_gaps(bench.pooled(real), real)
    assert all(v == {"shift": 0.0, "std_ratio": 1.0, "rough_ratio": 1.0} for v in same.values())
    smooth = [np.cumsum(m, axis=0) / 10 + 1.0 for m in real]   # other statistics, much smoother steps
    mixed = [np.concatenate([m[:, :4], s[:, 4:]], axis=1) for m, s in zip(real, smooth)]
    gaps = bench.feature_gaps(bench.pooled(real), mixed)
    assert gaps["root_rot_vel"] == same["root_rot_vel"] and gaps["ric"]["shift"] > 0.5
    assert gaps["vel"]["rough_ratio"] == pytest.approx(0.1 / np.sqrt(2), rel=0.05)   # real steps: std √2
    assert all(name in bench.table(reps) for name in bench.ROWS) and "held-out composition" in bench.table(reps)
    assert len(rep["VQ-VAE reconstruction"]["fid_by_phases"]) == 4 and "fid_by_phases" not in built  # other: none
    assert sum(rep["ground truth"]["phase_items"]) == rep["VQ-VAE reconstruction"]["items"]
    assert "FID by item" not in bench.table(reps)         # printed only when every row has them
    assert "FID by item" in bench.table([{k: v for k, v in reps[0].items() if k != bench.ROWS[4]}])
    # a redraw of the same corpus (same names and captions, other motion): the ground truth's items and captions
    twins = [TestItem(it.name, it.motion[::-1].copy(), it.captions) for it in items]
    assert bench.same_items(items, twins).keys() == {it.name for it in items} and not bench.same_items(items, other)
    rep = bench.run(ev, items, VQReconSource(bundle), CheckpointGenerator(bundle, encoder=HashEncoder(), batch=8),
                    replications=1, rows=(bench.ROWS[0], bench.ROWS[4]), other=(twins, set(), {}))[0]
    rng = np.random.default_rng(0)
    picked, captions, crops = bench.draw_items(items, rng)
    o_rng, by_name = np.random.default_rng([0, 1]), {t.name: t for t in twins}
    mirrored = [crop_motion(by_name[it.name].motion, o_rng) for it in picked]
    assert rep["real (another corpus build)"]["fid"] == pytest.approx(bench.M.fid(ev_embed(ev, crops),
                                                                                   ev_embed(ev, mirrored)), rel=1e-6)
    # matched by caption only: with every caption text on one item the twins are the same; a text on two items
    # draws either item's redrawn motion
    unique = [TestItem(it.name, it.motion, [dataclasses.replace(c, text=f"{it.name}: {c.text}") for c in it.captions])
              for it in items]
    utwins = [TestItem(it.name, it.motion[::-1].copy(), it.captions) for it in unique]
    by = {m: bench.run(ev, unique, VQReconSource(bundle), CheckpointGenerator(bundle, encoder=HashEncoder(), batch=8),
                       replications=1, rows=(bench.ROWS[4],), other=(utwins, set(), {}), other_match=m)[0]
          for m in ("item", "caption")}
    assert by["caption"][bench.ROWS[4]]["fid"] == pytest.approx(by["item"][bench.ROWS[4]]["fid"], rel=1e-9)
    shared = [TestItem("a", twins[0].motion, twins[0].captions), TestItem("b", twins[1].motion, twins[0].captions),
              TestItem("c", twins[2].motion, twins[2].captions)]
    texts = [twins[0].captions[0].text] * 200 + [twins[2].captions[0].text] * 20
    got = [t.name for t in bench.caption_twins(texts, shared, np.random.default_rng(0))]
    assert set(got[:200]) == {"a", "b"} and 60 < got[:200].count("a") < 140 and set(got[200:]) == {"c"}


def test_fid_breakdown_thirds_cover_the_motion_in_its_own_time():
    bench = _fid_breakdown()
    m = np.arange(30)[:, None] * np.ones((1, 3))
    assert [w[:, 0].tolist() for w in bench.thirds(m)] == [list(range(0, 10)), list(range(10, 20)), list(range(20, 30))]
    short = bench.thirds(m[:12])                    # thirds of 4 frames are widened to 8, inside the motion
    assert [(w[0, 0], len(w)) for w in short] == [(0, 8), (4, 8), (4, 8)]
    assert all(len(w) == 5 for w in bench.thirds(m[:5]))            # shorter than 8: the whole motion


def test_fid_breakdown_phase_counts_come_from_the_corpus_labels(tmp_path):
    from parco.corpus.build import CorpusConfig, build_corpus
    from parco.eval.testset import load_test_items

    bench = _fid_breakdown()
    root = tmp_path / "c"
    build_corpus(root, CorpusConfig(clips=24, seed=7), jobs=1, log=lambda *_: None)
    items = load_test_items(root, "train")
    phases = bench.phase_counts(root, items)
    assert set(phases) == {it.name for it in items}
    for it in items:
        clip, _, line = it.name.partition("#")
        segments = len(json.loads((root / "labels" / f"{clip}.json").read_text())["segments"])
        assert phases[it.name] == (0 if line else segments) and 0 <= phases[it.name] <= 3
    assert any("#" in it.name for it in items) and max(phases.values()) > 1
    assert bench.phase_counts(tmp_path, items) == {}                # no labels: no phase split


def test_bad_evaluator_spec_is_one_line_error(world, capsys):
    tmp, root, ckpt = world
    rc = parco_main(["eval", "--checkpoint", str(ckpt), "--dataset", str(root), "--evaluator", "bogus",
                     "--source", "real", "-q"])
    assert rc == 2 and "unknown evaluator 'bogus'" in capsys.readouterr().err


def test_sampling_flags_are_recorded_and_checked(world, capsys):
    tmp, root, ckpt = world
    out = tmp / "sampling.json"
    ev = tmp / "ev.safetensors"
    if not ev.is_file():
        assert parco_main(["eval", "--dataset", str(root), "--train-evaluator", str(ev), "--steps", "2", "-q"]) == 0
    rc = parco_main(["eval", "--checkpoint", str(ckpt), "--dataset", str(root), "--evaluator", f"corpus:{ev}",
                     "--source", "real", "--replications", "1", "--temperature", "0.7", "--top-k", "5",
                     "--stop", "mean", "--threads", "1", "-o", str(out), "-q"])
    assert rc == 0
    assert json.loads(out.read_text())["sampling"] == {"greedy": False, "top_k": 5, "temperature": 0.7, "stop": "mean",
                                                          "guidance": 1.0, "contrast": 0.0, "mirror": 0.0,
                                                          "draw": 1.0, "draw_tokens": None}
    capsys.readouterr()
    for flags, needle in ((["--top-k", "-1"], "--top-k"), (["--temperature", "0"], "--temperature"),
                          (["--rerank", "0"], "--rerank"), (["--side-contrast", "-1"], "--side-contrast"),
                          (["--draw-guidance", "-1"], "--draw-guidance")):
        rc = parco_main(["eval", "--checkpoint", str(ckpt), "--dataset", str(root), "--source", "real", "-q"] + flags)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0]


def test_text_match_is_the_cosine_of_the_shipped_evaluators_embeddings(world):
    from parco.eval.corpus_evaluator import shipped_evaluator
    from parco.pipeline import candidate_match
    from parco.eval.protocol import pad_batch
    from parco.eval.testset import Caption, load_test_items
    from parco.motion import HumanMotion

    _, root, _ = world
    motions = [it.motion for it in load_test_items(root, "test")[:3]]
    ev = shipped_evaluator()
    got = ev.text_match("a person waves the left arm", motions)
    t = ev.embed_texts([Caption("a person waves the left arm", ())])[0]
    want = ev.embed_motions(*pad_batch(motions, ev.mean, ev.std)) @ t
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert got.shape == (3,) and np.all(np.abs(got) <= 1 + 1e-9)
    hm = [HumanMotion(joints=np.zeros((len(m), 22, 3), np.float32), fps=20.0, skeleton="smpl22", features=m)
          for m in motions]
    assert candidate_match("a person waves the left arm", hm) == [round(float(x), 4) for x in got]
    kit = [HumanMotion(joints=np.zeros((8, 22, 3), np.float32), fps=20.0, skeleton="smpl22",
                       features=np.zeros((8, 251), np.float32))]
    assert candidate_match("a person walks", kit) is None       # features the evaluator cannot read: no text key


def test_reranked_generator_keeps_the_pick_of_select_candidate(world):
    from parco.eval.sources import CheckpointGenerator, RerankedGenerator, load_bundle
    from parco.features import decode
    from parco.motion import HumanMotion
    from parco.pipeline import candidate_match, select_candidate
    from parco.sampling import sample

    _, root, ckpt = world
    base = CheckpointGenerator(load_bundle(ckpt), encoder=HashEncoder(), batch=8)
    rr = RerankedGenerator(base, 3)
    texts = ["a person waves the left arm", "a person kicks with the right leg"]
    out = rr.generate(texts, np.random.default_rng(0))
    assert len(out) == 2 and len(rr.picks) == 2 and all(0 <= i < 3 for i in rr.picks)
    # the same draw by hand: one batch of 2 x 3 candidates, candidate k of text t at row 3t + k
    gen = torch.Generator().manual_seed(int(np.random.default_rng(0).integers(2 ** 31)))
    res = sample(base.trans, HashEncoder().encode(texts).repeat_interleave(3, 0), greedy=False, generator=gen)
    for t, text in enumerate(texts):
        feats = [base._decode(res.decode_ids(3 * t + k)) for k in range(3)]
        motions = [HumanMotion(joints=decode(f, "humanml3d"), fps=20.0, skeleton="smpl22", features=f) for f in feats]
        i = select_candidate(motions, match=candidate_match(text, motions))[0]
        assert i == rr.picks[t] and np.array_equal(out[t], feats[i])
    with pytest.raises(Exception, match="candidates"):
        RerankedGenerator(base, 0)


def test_eval_notes_when_it_samples_below_the_checkpoints_recommended_guidance(world):
    from parco.eval.cli import sampling_note
    from parco.model_zoo import Sampling
    from parco.train.ckpt import load_bundle

    _, _, ckpt = world
    plain = load_bundle(ckpt)
    guided = load_bundle(ckpt)
    guided.extra = {"guidance": 2.5, "cond_drop": 0.1}
    assert "recommends --guidance 2.5," in sampling_note(guided, Sampling(), "ck")
    assert sampling_note(guided, Sampling(guidance=2.5), "ck") is None
    assert sampling_note(guided, Sampling(guidance=1.0), "ck") is None
    assert sampling_note(plain, Sampling(), "ck") is None and sampling_note(None, Sampling(), "ck") is None
    guided.extra |= {"stop": "mean"}
    note = sampling_note(guided, None, "ck")
    assert "guidance 1 and stop rule any" in note and "recommends --guidance 2.5 --stop mean," in note
    assert "recommends --stop mean," in sampling_note(guided, Sampling(guidance=2.5), "ck")
    assert sampling_note(guided, Sampling(guidance=2.5, stop="any"), "ck") is None      # both given: nothing to say
    guided.extra |= {"top_k": 10}
    assert "recommends --guidance 2.5 --stop mean --top-k 10," in sampling_note(guided, Sampling(), "ck")
    assert sampling_note(guided, Sampling(guidance=2.5, stop="any", top_k=0), "ck") is None
    guided.extra |= {"contrast": 0.5}
    assert "sampling with no side contrast (" in sampling_note(guided, Sampling(guidance=2.5, stop="any", top_k=0), "ck")
    assert "recommends --top-k 10 --side-contrast 0.5," in sampling_note(guided, Sampling(guidance=2.5, stop="any"),
                                                                         "ck")
    guided.extra |= {"draw": 1.0, "draw_tokens": 2}
    note = sampling_note(guided, Sampling(guidance=2.5, stop="any", top_k=10, contrast=0.5), "ck")
    assert "sampling with the plain guided draw (" in note and "recommends --draw-guidance 1 --draw-tokens 2," in note
    assert sampling_note(guided, Sampling(guidance=2.5, stop="any", top_k=10, contrast=0.5, draw=2.5), "ck") is None
    guided.transformer = None   # a VQ-only checkpoint samples nothing
    assert sampling_note(guided, Sampling(), "ck") is None


def test_fid_breakdown_splits_the_mean_term_by_caption_word():
    """Items carrying 'both' (a quarter) hold the whole shift: their share is 1 and their own shift is 4x the
    whole's; a word on too few items or on too many is left out."""
    bench = _fid_breakdown()
    n, rng = 200, np.random.default_rng(0)
    gt = rng.standard_normal((n, 4))
    texts = [("a person waves both hands" if i % 4 == 0 else "a person walks forward slowly") for i in range(n)]
    texts[1] = "a person jumps"                                      # 'jumps': one item only
    e = gt.copy()
    e[::4] += np.array([0.2, 0.0, 0.0, 0.0])
    words = bench.mean_term_by_word(gt, e, texts)
    assert words["both"][0] == 50 and words["both"][1] == pytest.approx(1.0)
    assert words["both"][2] == pytest.approx(0.04) and words["hands"] == words["both"]
    # 'forward' is on 149 items (74 %, over WORD_MAX_SHARE), 'a' and 'person' on all, 'jumps' on one
    assert not {"forward", "a", "person", "jumps"} & set(words)
