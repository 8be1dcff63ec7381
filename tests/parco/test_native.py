"""Native decode kernels (parco.native): each kernel against the torch ops it replaces, the
compile-and-cache steps, and the fallback to the torch path when nothing can be built."""
from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F

from parco import native
from parco.config import TransformerConfig
from parco.errors import ParcoError
from parco.sampling import BACKEND_ENV, decode_plan, resolve_backend, sample
from parco.transformer import ParCoTransformer


@pytest.fixture(scope="module")
def kernels():
    k = native.kernels()
    if k is None:
        pytest.skip(f"native decode kernels unavailable: {native.status()}")
    return k


@pytest.fixture
def fresh_state(monkeypatch, tmp_path):
    """A build state of its own (a private cache folder); the process's kernels come back after."""
    monkeypatch.setenv(native.NATIVE_CACHE_ENV, str(tmp_path))
    native._reset_for_tests()
    yield tmp_path
    native._reset_for_tests()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.int8])
@pytest.mark.parametrize("M", [1, 2, 7, 13])
@pytest.mark.parametrize("K, N", [(256, 768), (96, 513), (32, 96), (1280, 256)])
def test_gemm_with_its_epilogue_equals_torch(kernels, dtype, M, K, N):
    why = kernels.runs({torch.float32: "fp32", torch.bfloat16: "bf16", torch.int8: "int8"}[dtype])
    if why:
        pytest.skip(why)
    g = torch.Generator().manual_seed(M * 1000 + N)
    P, p0, Ps = 6, 2, 3
    w, b = torch.randn(P, K, N, generator=g) * 0.1, torch.randn(P, N, generator=g)
    x, res = torch.randn(P, M, K, generator=g), torch.randn(P, M, N, generator=g)
    lin = native.pack(w, b, dtype)
    xs, ws = x[p0:p0 + Ps], w[p0:p0 + Ps]
    if dtype == torch.bfloat16:                                   # bf16-rounded operands, float32 sums
        xs, ws = xs.bfloat16().float(), ws.bfloat16().float()
    elif dtype == torch.int8:       # int8 weights per column, int16 activations per row, exact int32 sums
        q, scale = native.quantize_int8(w)
        ws = (q.float() * scale[:, None])[p0:p0 + Ps]
        step = xs.abs().amax(-1, keepdim=True) / native.I16_RANGE
        xs = torch.round(xs * (1.0 / step)) * step
    lin_out = torch.baddbmm(b[p0:p0 + Ps, None], xs, ws)
    plain = kernels.gemm(x[p0:p0 + Ps].contiguous(), lin, p0)
    fused = kernels.gemm(x[p0:p0 + Ps].contiguous(), lin, p0, gelu=True, res=res[p0:p0 + Ps].contiguous(), alpha=0.7)
    torch.testing.assert_close(plain, lin_out, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(fused, res[p0:p0 + Ps] + 0.7 * F.gelu(lin_out), atol=2e-5, rtol=1e-5)


def test_bf16_and_int8_packing_need_an_even_input_width_int8_one_it_can_sum():
    for dtype in (torch.bfloat16, torch.int8):
        with pytest.raises(ValueError, match="even input width"):
            native.pack(torch.zeros(2, 3, 16), None, dtype)
    with pytest.raises(ValueError, match="input widths up to 4096"):
        native.pack(torch.zeros(1, 4098, 16), None, torch.int8)


def test_int8_quantisation_is_per_output_column():
    w = torch.tensor([[[1.0, 0.0, -2.0], [-0.25, 0.0, 0.5]]])        # (P=1, K=2, N=3); column 1 all zero
    q, scale = native.quantize_int8(w)
    assert torch.equal(scale, torch.tensor([[1 / 127, 1.0, 2 / 127]]))
    assert torch.equal(q, torch.tensor([[[127, 0, -127], [-32, 0, 32]]], dtype=torch.int8))   # (-31.75, 31.75)


def test_layernorm_others_and_attention_equal_torch(kernels):
    g = torch.Generator().manual_seed(1)
    P, M, D, p0, Ps = 6, 4, 32, 1, 3
    x, w, b = torch.randn(P, M, D, generator=g) * 3 + 1, torch.randn(P, D, generator=g), torch.randn(P, D, generator=g)
    got = kernels.layernorm(x[p0:p0 + Ps].contiguous(), w, b, 1e-5, p0)
    ref = torch.addcmul(b[p0:p0 + Ps, None], F.layer_norm(x[p0:p0 + Ps], (D,), eps=1e-5), w[p0:p0 + Ps, None])
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    ref = torch.stack([torch.cat([x[q] for q in range(P) if q != p], -1) for p in range(p0, p0 + Ps)])
    assert torch.equal(kernels.others(x, p0, Ps), ref)
    for B, n, pos in [(2, 1, 0), (2, 1, 20), (1, 4, 6)]:          # one new position, several (draft verify)
        H, hd, T = 4, 8, 51
        kv = torch.randn(2, P, B, H, T, hd, generator=g)
        kv_ref = kv.clone()
        qkv = torch.randn(Ps, B * n, 3 * H * hd, generator=g)
        got = kernels.attend(qkv, kv, p0, B, n, pos)
        h = qkv.view(Ps, B, n, 3, H, hd)
        kv_ref[:, p0:p0 + Ps, :, :, pos:pos + n] = h[:, :, :, 1:].permute(3, 0, 1, 4, 2, 5)
        q = h[:, :, :, 0].permute(0, 1, 3, 2, 4).reshape(Ps * B, H, n, hd)
        mask = torch.ones(n, pos + n, dtype=torch.bool).tril(diagonal=pos)
        ref = F.scaled_dot_product_attention(q, kv_ref[0, p0:p0 + Ps, :, :, :pos + n].flatten(0, 1),
                                             kv_ref[1, p0:p0 + Ps, :, :, :pos + n].flatten(0, 1), attn_mask=mask)
        ref = ref.view(Ps, B, H, n, hd).permute(0, 1, 3, 2, 4).reshape(Ps, B * n, H * hd)
        torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
        assert torch.equal(kv[:, :, :, :, :pos + n], kv_ref[:, :, :, :, :pos + n])   # keys/values written


def test_a_build_is_compiled_once_then_loaded_from_the_cache(kernels, fresh_state):
    assert native.kernels() is not None and native.status().startswith("compiled")
    built = sorted(p.name for p in fresh_state.iterdir())
    assert len(built) == 1 and built[0].startswith("decode_") and built[0].endswith(".so")   # no temporaries
    native._reset_for_tests()
    assert native.kernels() is not None and native.status().startswith("cached")


@pytest.mark.parametrize("how", ["off", "no compiler", "broken compiler", "no AVX-512"])
def test_without_kernels_the_sampler_runs_the_torch_path(fresh_state, monkeypatch, caplog, how):
    if how != "off" and (how == "no AVX-512") == native.cpu_has_avx512():   # "off" is checked first everywhere
        pytest.skip("this CPU " + ("has AVX-512F" if native.cpu_has_avx512() else
                                   "has no AVX-512F, so no compiler is looked for or run"))
    if how == "off":
        monkeypatch.setenv(native.NATIVE_ENV, "0")
    elif how == "no compiler":
        monkeypatch.setattr(native.cbuild, "find_compiler", lambda: None)
    else:
        monkeypatch.setenv("CC", "false")                             # a compiler that always fails
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8)).eval()
    cond = torch.randn(2, 8, generator=torch.Generator().manual_seed(0))
    with caplog.at_level(logging.WARNING, logger="parco.native"):
        assert resolve_backend(model, "fp32", "native") == "torch"
        got = sample(model, cond, max_tokens=6, return_logits=True)
        sample(model, cond, max_tokens=6)
    assert native.kernels() is None
    status = native.status()
    assert {"off": "off", "no compiler": "no C compiler", "broken compiler": "compile failed",
            "no AVX-512": "no AVX-512F"}[how] in status
    warned = [r for r in caplog.records if r.name == "parco.native"]
    assert len(warned) == (0 if how == "off" else 1) and all("torch path" in r.getMessage() for r in warned)
    assert not list(fresh_state.iterdir())                            # nothing half-written
    ref = sample(model, cond, max_tokens=6, return_logits=True, backend="torch")
    assert torch.equal(got.tokens, ref.tokens) and torch.equal(got.logits, ref.logits)


def test_backend_choice(kernels, monkeypatch):
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8)).eval()
    assert decode_plan(model).backend == "native"                         # the default where it builds
    assert decode_plan(model, "int8").backend == ("native" if kernels.has_vnni else "torch")
    assert decode_plan(model, "int8", "torch").stacked is False          # torch int8: per part (fbgemm)
    monkeypatch.setenv(BACKEND_ENV, "torch")
    assert decode_plan(model).backend == "torch"
    assert decode_plan(model, backend="native").backend == "native"      # the argument wins
    monkeypatch.setenv(BACKEND_ENV, "cuda")
    with pytest.raises(ValueError, match=BACKEND_ENV):
        decode_plan(model)
    with pytest.raises(ValueError, match="backend must be one of"):
        sample(model, torch.zeros(1, 8), backend="fast")


@pytest.mark.parametrize("variant", [{"fuse_variant": "paper"}, {"fuse": False}, {"parts": "uplow"}])
def test_native_sampler_equals_torch_on_the_config_variants(kernels, variant):
    torch.manual_seed(2)
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8, **variant)).eval()
    cond = torch.randn(3, 8, generator=torch.Generator().manual_seed(5))
    ref = sample(model, cond, max_tokens=12, min_tokens=12, return_logits=True, backend="torch")
    got = sample(model, cond, max_tokens=12, min_tokens=12, return_logits=True, backend="native")
    assert decode_plan(model, backend="native").backend == "native"
    assert torch.equal(got.tokens, ref.tokens)
    torch.testing.assert_close(got.logits, ref.logits, atol=1e-5 * float(ref.logits.abs().max()), rtol=1e-5)


def test_a_native_bf16_plan_runs_many_row_steps_on_torch_bf16(kernels):
    """From NATIVE_BF16_MAX_ROWS rows a step is compute-bound and torch's bf16 ops (oneDNN) are the
    faster; the plan builds the stacked torch weights then and gives the torch bf16 plan's logits."""
    if not kernels.has_bf16:
        pytest.skip("no AVX512-BF16")
    from parco.sampling import NATIVE_BF16_MAX_ROWS
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8)).eval()
    plan, ref = decode_plan(model, "bf16", "native"), decode_plan(model, "bf16", "torch")
    B = NATIVE_BF16_MAX_ROWS
    cond = torch.randn(B, 8, generator=torch.Generator().manual_seed(1))
    tok = torch.randint(0, 10, (B, model.cfg.n_parts, 1), generator=torch.Generator().manual_seed(2))
    outs = []
    for p in (plan, ref):
        cache = p.new_cache(B)
        with torch.no_grad():
            p.step(None, cond, cache, 0)
            outs.append(p.step(tok, None, cache, 1))
    assert plan._stacked_built and plan.backend == "native"
    assert plan.step_backend(B) == "torch" and plan.step_backend(B - 1) == "native"
    torch.testing.assert_close(outs[0], outs[1], atol=1e-6, rtol=0)


@pytest.mark.parametrize("without", ["vnni", "bf16"])
def test_a_build_without_an_instruction_set_runs_that_precision_on_torch(fresh_state, monkeypatch, caplog, without):
    """``PARCO_NATIVE_WITHOUT`` builds as for a CPU that lacks the instructions: that precision (and a
    draft in it) falls back to the torch path with one warning naming the reason; fp32 stays native."""
    monkeypatch.setenv(native.NATIVE_WITHOUT_ENV, without)
    if native.kernels() is None:
        pytest.skip(f"native decode kernels unavailable: {native.status()}")
    precision = {"vnni": "int8", "bf16": "bf16"}[without]
    model = ParCoTransformer(TransformerConfig.preset("tiny", cond_dim=8)).eval()
    cond = torch.randn(1, 8, generator=torch.Generator().manual_seed(0))
    with caplog.at_level(logging.WARNING, logger="parco.native"):
        assert native.kernels().runs(precision) is not None
        assert {"vnni": "no AVX512-VNNI", "bf16": "no AVX512-BF16"}[without] in native.status()
        assert resolve_backend(model, precision, "native") == "torch"
        got = sample(model, cond, max_tokens=6, draft=precision, backend="native")
        sample(model, cond, max_tokens=6, precision=precision, backend="native")
    warned = [r.getMessage() for r in caplog.records if r.name == "parco.native"]
    assert len(warned) == 1 and {"vnni": "AVX512-VNNI", "bf16": "AVX512-BF16"}[without] in warned[0]
    assert resolve_backend(model, "fp32", "native") == "native"
    assert torch.equal(got.tokens, sample(model, cond, max_tokens=6, backend="torch").tokens)


def test_an_unknown_instruction_set_to_leave_out_is_an_error(fresh_state, monkeypatch):
    monkeypatch.setenv(native.NATIVE_WITHOUT_ENV, "avx9")
    with pytest.raises(ParcoError, match="PARCO_NATIVE_WITHOUT"):
        native.kernels()
