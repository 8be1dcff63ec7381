"""``model_zoo.Sampling``: one value for the sampling options, checked on construction, filled from the checkpoint's
recommendation or the official sampler's values, and used as it says by the sampler, ``parco generate`` and eval."""
from __future__ import annotations

import argparse
import math

import pytest
import torch

from parco.model_zoo import PromptError, Sampling, add_sampling_arguments
from parco.sampling import sample
from test_model_sampling import COND, model  # noqa: F401  (the sharp-logit tiny model fixture)

SHIPPED = {"guidance": 3.0, "stop": "mean", "top_k": 5, "cond_drop": 0.1}   # the shape of a shipped record


def test_none_fields_take_the_checkpoints_recommendation_or_the_official_values():
    assert Sampling().resolve(SHIPPED) == Sampling(top_k=5, stop="mean", guidance=3.0)
    assert Sampling().resolve(SHIPPED, official=True) == Sampling(top_k=0, stop="any", guidance=1.0)
    assert Sampling().resolve({}) == Sampling(top_k=0, stop="any", guidance=1.0)   # a checkpoint naming none
    given = Sampling(top_k=0, stop="any", guidance=2.0, temperature=0.9)
    assert given.resolve(SHIPPED) == given == given.resolve(SHIPPED, official=True)   # what is given wins
    assert Sampling(top_k=7).resolve(SHIPPED) == Sampling(top_k=7, stop="mean", guidance=3.0)
    assert Sampling(greedy=True).resolve(SHIPPED).greedy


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
])
def test_bad_values_are_one_line_errors_naming_the_flag(kwargs, flag):
    with pytest.raises(PromptError, match=flag) as info:
        Sampling(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("extra, needle", [({"stop": "x"}, r'extra\["stop"\] is \'x\''),
                                           ({"top_k": -3}, r'extra\["top_k"\] is -3'),
                                           ({"top_k": "5"}, r'extra\["top_k"\] is \'5\'')])
def test_an_unusable_recommendation_is_refused(extra, needle):
    with pytest.raises(PromptError, match=needle):
        Sampling().resolve(extra, "ck")


def test_options_are_the_samplers_keywords_of_a_resolved_value_only():
    with pytest.raises(ValueError, match="not resolved"):
        Sampling().options()
    assert Sampling().resolve(SHIPPED).options() == {"greedy": False, "top_k": 5, "temperature": 1.0,
                                                     "stop": "mean", "guidance": 3.0}
    assert Sampling().resolve({}).options()["top_k"] is None            # 0: every id


def test_label_names_what_differs_from_the_official_sampler():
    assert Sampling().resolve({}).label() == ""
    assert Sampling().resolve(SHIPPED).label() == "guidance 3, stop mean, top-k 5"
    assert Sampling(temperature=0.9).resolve({}).label() == "temperature 0.9"
    assert Sampling(greedy=True, temperature=0.9).resolve(SHIPPED).label() == "guidance 3, stop mean"  # argmax: no draws


def test_flags_round_trip_through_the_shared_parser():
    p = argparse.ArgumentParser()
    add_sampling_arguments(p)
    assert Sampling.from_args(p.parse_args([])) == Sampling()
    got = Sampling.from_args(p.parse_args(["--top-k", "0", "--stop", "any", "--guidance", "2", "--temperature", "0.8",
                                           "--greedy"]))
    assert got == Sampling(greedy=True, top_k=0, temperature=0.8, stop="any", guidance=2.0)
    with pytest.raises(PromptError, match="--top-k"):
        Sampling.from_args(p.parse_args(["--top-k", "-2"]))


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


def test_the_embedded_model_samples_at_its_recommended_top_k_and_says_so():
    from parco.model_zoo import load_default

    m = load_default()
    k = m.sampling().top_k
    assert k == m.ckpt.extra["top_k"] > 0
    text = "a person waves with the right hand"
    default = m.generate_full(text, seed=2, length_s=2.0)
    same = m.generate_full(text, seed=2, length_s=2.0, sampling=Sampling(top_k=k))
    every = m.generate_full(text, seed=2, length_s=2.0, sampling=Sampling(top_k=0))
    assert all((default.tokens[p] == same.tokens[p]).all() for p in default.tokens)
    assert f"top-k {k}" in default.motion.source and "top-k" not in every.motion.source
    assert any(default.tokens[p].shape != every.tokens[p].shape or (default.tokens[p] != every.tokens[p]).any()
               for p in default.tokens)
