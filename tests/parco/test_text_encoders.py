"""Text encoders: MiniLM pure-torch vs the package's sentence-transformers loader,
the left/right side features, CLIP's missing-model error, precomputed features."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from parco.text import (SIDE_DIM, CLIPTextEncoder, MiniLMEncoder, PrecomputedEncoder, TextEncoder,
                        TextEncoderError, bilateral_mask, build_text_encoder, phase_texts, side_clauses,
                        side_features)

PROMPTS = ["a person waves with the right hand", "a person waves with the left hand",
           "someone walks forward and then turns left", "", "Ünïcode: 人が歩く — kicks with the right leg"]


def _swap(text: str) -> str:
    return text.replace("right", "\0").replace("left", "right").replace("\0", "left")


@pytest.fixture(scope="module")
def minilm() -> MiniLMEncoder:
    return MiniLMEncoder()


@pytest.mark.parametrize("text, expected", [
    ("waves with the right hand", [1, 0, 0, 0, 0, 0]),
    ("raises his LEFT arm", [0, 1, 0, 0, 0, 0]),
    ("kicks with the right foot", [0, 0, 1, 0, 0, 0]),
    ("stands on the left leg and waves the right hand", [1, 0, 0, 1, 0, 0]),
    ("walks and turns left", [0, 0, 0, 0, 0, 1]),
    ("jumps in place", [0, 0, 0, 0, 0, 0]),
])
def test_side_features_golden(text, expected):
    assert side_features(text).tolist() == expected


@pytest.mark.parametrize("text", PROMPTS)
def test_side_features_swap_exactly_under_left_right_exchange(text):
    a, b = side_features(text), side_features(_swap(text))
    assert np.array_equal(a.reshape(3, 2)[:, ::-1], b.reshape(3, 2))


def test_minilm_torch_matches_sentence_transformers(minilm):
    ref = MiniLMEncoder(side=False, backend="sentence-transformers").encode(PROMPTS)
    got = minilm.encode(PROMPTS)
    assert got.shape == (len(PROMPTS), 384 + SIDE_DIM) and got.dtype == torch.float32
    assert torch.allclose(got[:, :384], ref, atol=1e-5)
    assert torch.allclose(got[:, :384].norm(dim=1), torch.ones(len(PROMPTS)), atol=1e-5)


def test_minilm_keeps_left_and_right_apart(minilm):
    r, l = minilm.encode(PROMPTS[:2])
    base_cos = torch.cosine_similarity(r[:384], l[:384], dim=0)
    full_cos = torch.cosine_similarity(r, l, dim=0)
    assert base_cos > 0.95  # the known MiniLM weakness the side features compensate
    assert full_cos < 0.6
    assert isinstance(minilm, TextEncoder) and minilm.dim == 390


def test_minilm_batch_independent_and_long_text_truncated(minilm):
    single = minilm.encode([PROMPTS[0]])
    batch = minilm.encode(PROMPTS)
    assert torch.allclose(single[0], batch[0], atol=1e-5)
    long = minilm.encode(["walk " * 5000])
    assert long.shape == (1, 390) and torch.isfinite(long).all()


def test_clip_missing_directory_says_what_to_put_where(tmp_path):
    enc = CLIPTextEncoder(tmp_path / "clip")
    assert enc.dim == 512
    with pytest.raises(TextEncoderError) as err:
        enc.encode(["a person walks"])
    msg = str(err.value)
    assert str(tmp_path / "clip") in msg and "config.json" in msg and "model.safetensors" in msg
    assert "openai/clip-vit-base-patch32" in msg and "never downloads" in msg


def test_build_from_spec_and_precomputed():
    assert build_text_encoder({"kind": "minilm", "side": False}).dim == 384
    assert build_text_encoder({"kind": "clip"}, clip_dir="/nonexistent").dim == 512
    with pytest.raises(TextEncoderError, match="unknown"):
        build_text_encoder({"kind": "glove"})
    feat = np.arange(8, dtype=np.float32)
    enc = PrecomputedEncoder(feat)
    out = enc.encode(["x", "y"])
    assert enc.dim == 8 and out.shape == (2, 8) and torch.equal(out[1], torch.arange(8.0))


def test_side_clauses_strip_side_words_and_route_to_slots():
    text = "a person touches his head with his right hand while reaching forward with his left hand, then turns left"
    got = [(c, m.tolist()) for c, m in side_clauses(text)]
    assert got == [("a person touches his head with his hand", [1, 0, 0, 0, 0, 0]),
                   ("reaching forward with his hand", [0, 1, 0, 0, 0, 0]),
                   ("turns", [0, 0, 0, 0, 0, 1])]
    assert side_clauses("a man jumps twice") == []


@pytest.mark.parametrize("clause, expected", [
    ("raises both arms", [1, 1, 0, 0, 0, 0]),
    ("waves with both hands", [1, 1, 0, 0, 0, 0]),
    ("swings his arms forward and back", [1, 1, 0, 0, 0, 0]),
    ("claps a few times", [1, 1, 0, 0, 0, 0]),
    ("jumps with both feet", [0, 0, 1, 1, 0, 0]),
    ("bends his knees", [0, 0, 1, 1, 0, 0]),
    ("raises the right arm", [0, 0, 0, 0, 0, 0]),   # a side word: the side rule routes it, not this one
    ("walks forward", [0, 0, 0, 0, 0, 0]),
    ("both of them walk", [0, 0, 0, 0, 0, 0]),
    ("waves a hand", [0, 0, 0, 0, 0, 0]),            # one hand, side unknown: no slot
])
def test_bilateral_mask_golden(clause, expected):
    assert bilateral_mask(clause).tolist() == expected


def test_bilateral_clauses_fill_both_slots_of_their_pair(minilm):
    text = "a person touches his head with his right hand, then claps while jumping with both feet"
    head_only = [("a person touches his head with his hand", [1, 0, 0, 0, 0, 0])]
    assert [(c, m.tolist()) for c, m in side_clauses(text)] == head_only
    got = [(c, m.tolist()) for c, m in side_clauses(text, bilateral=True)]
    assert got == [("a person touches his head with his hand", [1, 0, 0, 0, 0, 0]),
                   ("claps", [1, 1, 0, 0, 0, 0]), ("jumping with both feet", [0, 0, 1, 1, 0, 0])]
    enc = MiniLMEncoder(side="slots", phases=1, bilateral=True)
    assert enc.spec == {"kind": "minilm", "side": "slots", "phases": 1, "bilateral": True}
    assert build_text_encoder(enc.spec).spec == enc.spec and enc.dim == MiniLMEncoder(side="slots", phases=1).dim
    cond = enc.encode([text])[0]
    slots = cond[390:390 + 6 * 384].view(6, 384)
    head, clap, jump = minilm.embed(["a person touches his head with his hand", "claps", "jumping with both feet"])
    assert torch.allclose(slots[0], (head + clap) / 2, atol=1e-5) and torch.allclose(slots[1], clap, atol=1e-5)
    assert torch.allclose(slots[2], jump, atol=1e-5) and torch.allclose(slots[3], jump, atol=1e-5)
    assert slots[4:].abs().max() == 0
    plain = MiniLMEncoder(side="slots", phases=1)
    ref = plain.encode([text])[0]
    assert torch.equal(cond[:390], ref[:390]) and torch.equal(cond[-384:], ref[-384:])
    a, b = enc.encode([text, _swap(text)])   # left/right exchange still swaps the slots exactly
    perm = [1, 0, 3, 2, 5, 4]
    assert torch.allclose(a[390:390 + 6 * 384].view(6, 384)[perm], b[390:390 + 6 * 384].view(6, 384), atol=1e-6)


@pytest.mark.parametrize("spec, match", [
    ({"kind": "minilm", "side": True, "bilateral": True}, "need side 'slots'"),
    ({"kind": "minilm", "side": "slots", "bilateral": "yes"}, "bilateral 'yes' unusable"),
])
def test_bad_bilateral_spec_is_one_clear_error(spec, match):
    with pytest.raises(TextEncoderError, match=match):
        build_text_encoder(spec)


def test_slot_condition_swaps_exactly_under_left_right_exchange(minilm):
    slots = MiniLMEncoder(side="slots")
    text = "someone waves the right hand while kicking with the left leg"
    a, b = slots.encode([text, _swap(text)])
    assert slots.dim == a.shape[0] == 384 + 6 + 6 * 384
    sa, sb = a[390:].view(6, 384), b[390:].view(6, 384)
    perm = [1, 0, 3, 2, 5, 4]
    assert torch.allclose(sa[perm], sb, atol=1e-6)
    assert sa[0].norm() > 0.99 and sa[3].norm() > 0.99 and sa[1].norm() == 0 and sa[2].norm() == 0
    assert torch.cosine_similarity(a, b, dim=0) < 0.7
    assert torch.allclose(a[:390], minilm.encode([text])[0], atol=1e-5)


@pytest.mark.parametrize("text, expected", [
    ("a woman walks straight ahead, then turns right in place, then claps.",
     ["a woman walks straight ahead", "turns right in place", "claps"]),
    ("someone jumps and waves, and then kicks; after that sits down. finally bows",
     ["someone jumps and waves", "kicks", "sits down", "bows"]),
    ("a person waves the left hand", ["a person waves the left hand"]),
    ("Then.", []),
    ("a person stands next to a chair and waves", ["a person stands next to a chair and waves"]),
    ("walks 1.5 meters forward", ["walks 1.5 meters forward"]),
    ("walks, and after that, sits", ["walks", "sits"]),
    ("walks. Then: sits", ["walks", "sits"]),
])
def test_phase_texts_golden(text, expected):
    assert phase_texts(text) == expected


def test_phase_slots_hold_each_phase_in_order(minilm):
    """Slot k is phase k's own embedding, phases past the last slot are averaged into it, missing phases
    are zeros, and the condition before the phase slots is the plain slot encoder's."""
    enc = MiniLMEncoder(side="slots", phases=2)
    text = "a man walks forward while waving, then turns left, after that sits down"
    one = "a man claps"
    cond = enc.encode([text, one])
    assert enc.dim == cond.shape[1] == 384 + 6 + 6 * 384 + 2 * 384
    assert enc.spec == {"kind": "minilm", "side": "slots", "phases": 2}
    slots = cond[:, -2 * 384:].view(2, 2, 384)
    walk, turn, sit, clap = minilm.embed(["a man walks forward while waving", "turns left", "sits down", one])
    assert torch.allclose(slots[0, 0], walk, atol=1e-5)
    assert torch.allclose(slots[0, 1], (turn + sit) / 2, atol=1e-5)
    assert torch.allclose(slots[1, 0], clap, atol=1e-5) and slots[1, 1].abs().max() == 0
    assert torch.allclose(cond[:, :-2 * 384], MiniLMEncoder(side="slots").encode([text, one]), atol=1e-5)
    assert "phases" not in MiniLMEncoder(side="slots").spec  # older specs (and caches keyed by them) unchanged
    with pytest.raises(TextEncoderError, match="phase slots"):
        MiniLMEncoder(phases=-1)
    assert enc.encode([]).shape == (0, enc.dim)


def _tiny_clip_dir(path):
    """A random-weight CLIPTextModelWithProjection + a byte-level vocab in the HF directory layout."""
    import json

    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    printable = [*range(33, 127), *range(161, 173), *range(174, 256)]  # GPT-2 byte -> unicode table
    chars = [chr(b) for b in printable] + [chr(256 + i) for i in range(256 - len(printable))]
    vocab = {c: i for i, c in enumerate(chars)}
    vocab |= {c + "</w>": len(chars) + i for i, c in enumerate(chars)}
    vocab |= {"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1}
    path.mkdir()
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=77, projection_dim=512,
                         bos_token_id=len(vocab) - 2, eos_token_id=len(vocab) - 1, pad_token_id=len(vocab) - 1)
    torch.manual_seed(0)
    CLIPTextModelWithProjection(cfg).save_pretrained(str(path))
    return path


def test_clip_encoder_loads_a_local_hf_directory(tmp_path):
    clip = _tiny_clip_dir(tmp_path / "clip")
    enc = CLIPTextEncoder(clip, side=True)
    out = enc.encode(["a person waves with the right hand", "a person waves with the left hand"])
    assert out.shape == (2, 512 + SIDE_DIM) and torch.isfinite(out).all()
    assert not torch.allclose(out[0, :512], out[1, :512])  # projected features, not normalised
    assert out[0, 512:].tolist() == [1, 0, 0, 0, 0, 0] and out[1, 512:].tolist() == [0, 1, 0, 0, 0, 0]
    phased = CLIPTextEncoder(clip, side=True, phases=2)
    two = phased.encode(["a person waves with the right hand, then jumps"])
    assert phased.dim == two.shape[1] == 512 + SIDE_DIM + 2 * 512 and phased.spec["phases"] == 2
    assert torch.allclose(two[0, -512:], phased.embed(["jumps"])[0], atol=1e-5)
