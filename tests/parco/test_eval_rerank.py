"""Candidate reranking by the corpus evaluator's text match (product pipeline) and its part-control generator."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from parco.eval.synthetic import write_synthetic_dataset
from parco.pipeline import BALANCE_SLACK_M, candidate_match, pick_candidate

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_best_text_match_wins_among_balanced_candidates_only():
    scores = [0.10, 0.11, 0.10 + BALANCE_SLACK_M + 0.01, 1.05]   # balanced, balanced, unbalanced, short
    assert pick_candidate(scores) == 0                          # balance only: the old rule
    assert pick_candidate(scores, [0.2, 0.5, 0.1, 0.1]) == 1    # a balanced one with the better match
    assert pick_candidate(scores, [0.2, 0.3, 0.9, 0.1]) == 1    # the best match is clearly unbalanced: it loses
    assert pick_candidate(scores, [0.2, 0.3, 0.1, 0.9]) == 1    # a short clip loses too
    assert pick_candidate([0.12, 0.10], [0.4, 0.4]) == 1        # equal match: the more balanced one
    assert pick_candidate([1.11, 1.10], [0.9, 0.1]) == 0        # all short: the match decides inside the slack


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from parco.config import TransformerConfig, VQConfig
    from parco.train.ckpt import save_bundle
    from parco.transformer import ParCoTransformer
    from parco.vqvae import ParCoVQVAE

    tmp = tmp_path_factory.mktemp("rerank")
    root = write_synthetic_dataset(tmp / "data", n_clips=40)
    torch.manual_seed(0)
    vq = ParCoVQVAE(VQConfig.preset("tiny"), "humanml3d")
    with torch.no_grad():
        for m in vq.parts.values():
            m.quantizer.codebook.normal_()
    trans = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8))
    ckpt = save_bundle(tmp / "ckpt", vq=vq.eval(), mean=np.load(root / "Mean.npy"), std=np.load(root / "Std.npy"),
                       transformer=trans.eval(), text_encoder={"kind": "minilm"})
    return root, ckpt


class HashEncoder:  # deterministic stand-in for MiniLM (8 values from the text's bytes)
    def encode(self, texts):
        return torch.tensor([[((sum(t.encode()) * (k + 1)) % 17) / 17.0 for k in range(8)] for t in texts])


def test_text_match_is_the_cosine_of_the_shipped_evaluators_embeddings(world):
    from parco.eval.corpus_evaluator import shipped_evaluator
    from parco.eval.protocol import pad_batch
    from parco.eval.testset import Caption, load_test_items
    from parco.motion import HumanMotion

    root, _ = world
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
    from parco.pipeline import select_candidate
    from parco.sampling import sample

    root, ckpt = world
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
        i = select_candidate(motions, text=text)[0]
        assert i == rr.picks[t] and np.array_equal(out[t], feats[i])
    with pytest.raises(Exception, match="candidates"):
        RerankedGenerator(base, 0)
