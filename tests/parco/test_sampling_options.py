"""``model_zoo.Sampling``: one value for the sampling options, checked on construction, filled from the checkpoint's
recommendation or the official sampler's values, and used as it says by the sampler, ``parco generate`` and eval."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch

from parco.model_zoo import PromptError, Sampling, add_sampling_arguments
from parco.sampling import sample
from test_model_sampling import COND, model  # noqa: F401  (the sharp-logit tiny model fixture)

# the shape of a shipped record
SHIPPED = {"guidance": 3.0, "stop": "mean", "top_k": 5, "contrast": 0.5, "mirror": 100.0, "cond_drop": 0.1,
           "mirror_table": {"data": "corpus", "split": "train", "clip_pairs": 10}}
OFF = {"top_k": 0, "stop": "any", "guidance": 1.0, "contrast": 0.0, "mirror": 0.0, "draw": 1.0}   # the official sampler


def test_none_fields_take_the_checkpoints_recommendation_or_the_official_values():
    assert Sampling().resolve(SHIPPED) == Sampling(top_k=5, stop="mean", guidance=3.0, contrast=0.5, mirror=100.0,
                                                   draw=3.0)
    assert Sampling().resolve(SHIPPED, official=True) == Sampling(**OFF)
    assert Sampling().resolve({}) == Sampling(**OFF)   # naming none
    given = Sampling(top_k=0, stop="any", guidance=2.0, temperature=0.9, contrast=0.0, mirror=0.0, draw=2.0)
    assert given.resolve(SHIPPED) == given == given.resolve(SHIPPED, official=True)   # what is given wins
    assert Sampling(top_k=7).resolve(SHIPPED) == Sampling(top_k=7, stop="mean", guidance=3.0, contrast=0.5,
                                                          mirror=100.0, draw=3.0)
    assert Sampling(greedy=True).resolve(SHIPPED).greedy
    numpy = Sampling(top_k=np.int64(3), guidance=np.float32(2.0), contrast=np.float64(1),
                     mirror=np.float32(4)).resolve(SHIPPED)
    assert numpy == Sampling(top_k=3, stop="mean", guidance=2.0, contrast=1.0, mirror=4.0, draw=2.0)
    assert type(numpy.top_k) is int and type(numpy.contrast) is float and type(numpy.mirror) is float


def test_the_recommended_draw_guidance_weighs_the_top_k_candidates():
    rec = {**SHIPPED, "draw": 2.0}
    assert Sampling().resolve(rec).draw == 2.0
    assert Sampling(top_k=7).resolve(rec).draw == 2.0
    assert Sampling(guidance=4.0).resolve(rec).draw == 2.0            # its own setting, like the others
    assert Sampling(guidance=4.0, draw=1.5).resolve(rec).draw == 1.5
    assert Sampling().resolve(rec, official=True).draw == 1.0          # official: the plain draw at guidance 1
    assert type(Sampling(draw=np.float32(2)).resolve(rec).draw) is float
    # the candidates it weighs are the top-k's: every id draws plainly, and asking for both is refused (greedy
    # decoding ignores it)
    assert Sampling(top_k=0).resolve(rec).draw == 3.0
    with pytest.raises(PromptError, match="--draw-guidance 2 .*--top-k >= 1"):
        Sampling(top_k=0, draw=2.0).resolve(rec)
    assert Sampling(top_k=0, greedy=True, draw=2.0).resolve(rec).options()["draw_guidance"] is None
    assert Sampling(top_k=0, draw=3.0).resolve(rec).draw == 3.0        # equal to the guidance scale: plain
    for bad in (-1, True, math.nan):
        with pytest.raises(PromptError, match=r'extra\["draw"\]'):
            Sampling().resolve({**SHIPPED, "draw": bad}, "ck")


def test_draw_tokens_are_a_setting_of_their_own():
    rec = {**SHIPPED, "draw": 1.5, "draw_tokens": 4}
    assert Sampling().resolve(rec).draw_tokens == 4
    assert Sampling(draw=2.0).resolve(rec).draw_tokens == 4
    assert Sampling(draw=2.0).resolve(SHIPPED).draw_tokens is None  # none recommended: every token
    assert Sampling(draw_tokens=8).resolve(rec) == Sampling().resolve(rec).__class__(
        top_k=5, stop="mean", guidance=3.0, contrast=0.5, mirror=100.0, draw=1.5, draw_tokens=8)
    assert Sampling().resolve(rec, official=True).draw_tokens is None
    assert Sampling().resolve(rec).options()["draw_tokens"] == 4
    assert Sampling(draw=3.0).resolve(rec).options()["draw_tokens"] is None   # the plain draw: nothing to count
    assert Sampling().resolve(rec).label().endswith("draw guidance 1.5 for 4 tokens")
    assert Sampling(draw_tokens=0).resolve(rec).options()["draw_guidance"] is None
    assert type(Sampling(draw_tokens=np.int64(3)).draw_tokens) is int
    for bad in (-1, True, 2.5):
        with pytest.raises(PromptError, match=r'extra\["draw_tokens"\]'):
            Sampling().resolve({**rec, "draw_tokens": bad}, "ck")
        with pytest.raises(PromptError, match="--draw-tokens"):
            Sampling(draw_tokens=bad)


def test_guidance_other_than_one_needs_a_model_trained_with_null_conditions():
    assert Sampling(guidance=1.0).resolve({}).guidance == 1.0
    assert Sampling(guidance=3.0).resolve({"cond_drop": 0.1}).guidance == 3.0
    for extra in ({}, {"cond_drop": 0.0}):
        with pytest.raises(PromptError, match="--cond-drop"):
            Sampling(guidance=2.0).resolve(extra, "ckpt")


@pytest.mark.parametrize("kwargs, flag", [
    ({"top_k": -1}, "--top-k"), ({"top_k": True}, "--top-k"), ({"top_k": 2.5}, "--top-k"),
    ({"temperature": 0.0}, "--temperature"), ({"temperature": math.nan}, "--temperature"),
    ({"temperature": "hot"}, "--temperature"), ({"stop": "first"}, "--stop"),
    ({"guidance": -1.0}, "--guidance"), ({"guidance": math.inf}, "--guidance"),
    ({"contrast": -0.1}, "--side-contrast"), ({"contrast": math.nan}, "--side-contrast"),
    ({"mirror": -1.0}, "--mirror-arms"), ({"mirror": math.inf}, "--mirror-arms"),
    ({"draw": -1.0}, "--draw-guidance"), ({"draw": math.nan}, "--draw-guidance"),
])
def test_bad_values_are_one_line_errors_naming_the_flag(kwargs, flag):
    with pytest.raises(PromptError, match=flag) as info:
        Sampling(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("extra, needle", [({"stop": "x"}, r'extra\["stop"\] is \'x\''),
                                           ({"top_k": -3}, r'extra\["top_k"\] is -3'),
                                           ({"top_k": "5"}, r'extra\["top_k"\] is \'5\''),
                                           ({"contrast": -1}, r'extra\["contrast"\] is -1'),
                                           ({"contrast": "1"}, r'extra\["contrast"\] is \'1\''),
                                           ({"contrast": True}, r'extra\["contrast"\] is True'),
                                           ({"mirror": -2}, r'extra\["mirror"\] is -2'),
                                           ({"mirror": True}, r'extra\["mirror"\] is True'),
                                           ({"contrast": math.inf}, r'extra\["contrast"\] is inf')])
def test_an_unusable_recommendation_is_refused(extra, needle):
    with pytest.raises(PromptError, match=needle):
        Sampling().resolve(extra, "ck")


def test_options_are_the_samplers_keywords_of_a_resolved_value_only():
    with pytest.raises(ValueError, match="not resolved"):
        Sampling().options()
    assert Sampling().resolve(SHIPPED).options() == {"greedy": False, "top_k": 5, "temperature": 1.0,
                                                     "stop": "mean", "guidance": 3.0, "contrast": 0.5,
                                                     "draw_guidance": None, "draw_tokens": None}   # = guidance: plain
    assert Sampling(draw=2.0).resolve(SHIPPED).options()["draw_guidance"] == 2.0
    assert Sampling().resolve({}).options()["top_k"] is None            # 0: every id


def test_label_names_what_differs_from_the_official_sampler():
    assert Sampling().resolve({}).label() == ""
    assert Sampling().resolve(SHIPPED).label() == "guidance 3, stop mean, top-k 5, side contrast 0.5, mirror arms 100"
    assert Sampling(temperature=0.9).resolve({}).label() == "temperature 0.9"
    assert Sampling(greedy=True, temperature=0.9).resolve(SHIPPED).label() == "guidance 3, stop mean, side contrast 0.5"
    assert Sampling(draw=2.0).resolve(SHIPPED).label().endswith("mirror arms 100, draw guidance 2")
    assert Sampling(draw=2.0, greedy=True).resolve(SHIPPED).label() == "guidance 3, stop mean, side contrast 0.5"


def test_flags_round_trip_through_the_shared_parser():
    p = argparse.ArgumentParser()
    add_sampling_arguments(p)
    assert Sampling.from_args(p.parse_args([])) == Sampling()
    got = Sampling.from_args(p.parse_args(["--top-k", "0", "--stop", "any", "--guidance", "2", "--temperature", "0.8",
                                           "--greedy", "--side-contrast", "0.25", "--mirror-arms", "7",
                                           "--draw-guidance", "1.5", "--draw-tokens", "4"]))
    assert got == Sampling(greedy=True, top_k=0, temperature=0.8, stop="any", guidance=2.0, contrast=0.25, mirror=7.0,
                           draw=1.5, draw_tokens=4)
    with pytest.raises(PromptError, match="--top-k"):
        Sampling.from_args(p.parse_args(["--top-k", "-2"]))


class _WordEncoder:
    """A fake text encoder: each text's vector counts its words 'left' and 'right' (and records what it encoded)."""
    dim = 2

    def __init__(self):
        self.seen = []

    def encode(self, texts):
        self.seen += list(texts)
        return torch.tensor([[t.split().count("left"), t.split().count("right")] for t in texts], dtype=torch.float32)


def test_conditions_give_the_mirrored_prompt_as_the_negative_only_with_a_contrast():
    enc, texts = _WordEncoder(), ["wave the left hand", "jump", "Right foot, then left foot and left hand"]
    off = Sampling(contrast=0.0).conditions(enc, texts, repeat=2)
    assert off["negative"] is None and off["cond"].tolist() == [[1, 0], [1, 0], [0, 0], [0, 0], [2, 0], [2, 0]]
    enc.seen.clear()
    on = Sampling(contrast=1.0).conditions(enc, texts)
    assert on["cond"].tolist() == [[1, 0], [0, 0], [2, 0]] and on["negative"].tolist() == [[0, 1], [0, 0], [0, 2]]
    # only the prompts the mirror changes are encoded a second time ("Right" keeps its capital: "Left foot, ...")
    assert enc.seen == texts + ["wave the right hand", "Left foot, then right foot and right hand"]


@pytest.mark.parametrize("stop", ["any", "mean"])
def test_top_k_draws_only_among_the_k_most_likely_ids(model, stop):
    """Every drawn code is one of the step's K largest logits (End excluded from the codes under the mean rule),
    and the draws are not all the argmax (K > 1 is still random)."""
    cond = torch.randn(8, COND, generator=torch.Generator().manual_seed(5))
    res = sample(model, cond, greedy=False, top_k=3, stop=stop, return_logits=True,
                 generator=torch.Generator().manual_seed(11))
    end, seen, not_best = model.cfg.end_id, 0, 0
    for b in range(cond.shape[0]):
        n = int(res.lengths[b])
        for t in range(n):
            logits = res.logits[b, :, t].clone()
            if stop == "mean":
                logits[:, end] = float("-inf")
            top = torch.topk(logits, 3, dim=-1).indices
            tok = res.tokens[b, :, t]
            assert bool((top == tok[:, None]).any(dim=-1).all()), (b, t)
            seen += tok.numel()
            not_best += int((tok != logits.argmax(-1)).sum())
    assert seen > 100 and not_best > 0


@pytest.fixture(scope="module")
def embedded():
    from parco.model_zoo import load_default

    return load_default()


def _differs(a, b) -> bool:
    return any(a.tokens[p].shape != b.tokens[p].shape or (a.tokens[p] != b.tokens[p]).any() for p in a.tokens)


@pytest.mark.parametrize("field, official, words", [("guidance", 1.0, "guidance {:g}"), ("stop", "any", "stop {}"),
                                                    ("top_k", 0, "top-k {}"), ("contrast", 0.0, "side contrast {:g}"),
                                                    ("mirror", 0.0, "mirror arms {:g}"),
                                                    ("draw", 2.75, "draw guidance {:g}")])
def test_the_embedded_model_samples_with_its_recommendation_and_says_so(embedded, field, official, words):
    """Each recommended setting is what a call without it samples with, its motion's source names it, and the
    official value samples differently (the prompt names a side, so the side contrast acts on it; for the mirror
    coupling it gives both arms one action; the draw guidance's official value is the guidance scale, the plain
    guided draw)."""
    rec = getattr(embedded.sampling(), field)
    assert rec == embedded.ckpt.extra[field] != official
    if field == "draw" and embedded.ckpt.extra.get("draw_tokens") is not None:
        words += f" for {embedded.ckpt.extra['draw_tokens']} tokens"
    assert field != "guidance" or embedded.ckpt.extra["cond_drop"] > 0
    text, seeds = "a person walks forward, then waves with the right hand", (1, 2, 3)
    if field == "mirror":
        text = "a person walks forward, then waves with both hands"
    default = [embedded.generate_full(text, seed=s) for s in seeds]
    same = embedded.generate_full(text, seed=seeds[0], sampling=Sampling(**{field: rec}))
    off = [embedded.generate_full(text, seed=s, sampling=Sampling(**{field: official})) for s in seeds]
    assert not _differs(default[0], same)
    label = words.format(rec)
    items = lambda g: g.motion.source.rsplit("(", 1)[1].rstrip(")").split(", ")  # noqa: E731  (the label's items)
    assert label in items(default[0])
    assert not any(i.startswith(label.rsplit(" ", 1)[0] + " ") for i in items(off[0]))
    assert any(_differs(d, o) for d, o in zip(default, off))
