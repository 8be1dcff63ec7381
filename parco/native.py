"""Native decode kernels for ``parco.sampling`` (the C source is ``parco/native_decode.c``).

At first use the source is compiled by gcc (``-O3 -march=native``, AVX-512; bf16 kernels where the
CPU has AVX512-BF16, int8 kernels where it has AVX512-VNNI; nothing is compiled on a CPU without
AVX-512F) into ``$XDG_CACHE_HOME/parco_bridge/native/decode_<key>.so`` (``key``: a hash of source,
flags, compiler version and CPU flags; ``parco.cbuild`` builds it atomically)
and loaded with ctypes; later processes load the cached file. Without a compiler, on another
CPU, or when gcc fails, one warning names the reason and the sampler keeps its torch path;
``status()`` says which. ``PARCO_NATIVE=0`` never builds (torch path); ``PARCO_NATIVE_CACHE``
moves the cache folder; ``PARCO_NATIVE_WITHOUT=bf16,vnni`` builds without those instruction sets
(``-mno-...``), as on a CPU that lacks them: the kernels then report ``has_bf16`` / ``has_vnni``
False and those precisions run on the torch path (one warning, ``parco.sampling.resolve_backend``).

The kernels (one call = one slice of parts on the calling thread; ctypes releases the GIL):
batched GEMV / small GEMM over packed per-part weights in fp32, bf16 or int8 with a fused epilogue
(bias, exact GELU, scaled residual), LayerNorm with per-part affine, the coordination input
(concatenated other parts), causal attention over the KV cache that also writes the new
keys and values, one whole layer, and all layers of a step (``Kernels.layers``: the part slices'
threads meet at a spinning barrier between layers, one hand-off per step). See the C file for the
packed layouts.
"""
from __future__ import annotations

import ctypes
import logging
import os
import platform
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from parco import cbuild
from parco.errors import ParcoError

NATIVE_ENV = "PARCO_NATIVE"              # "0" (or off/no/false): never build, use the torch path
NATIVE_CACHE_ENV = "PARCO_NATIVE_CACHE"  # cache folder (default $XDG_CACHE_HOME/parco_bridge/native)
NATIVE_WITHOUT_ENV = "PARCO_NATIVE_WITHOUT"   # comma-separated of FEATURES: build without them
FEATURES = {"bf16": "-mno-avx512bf16", "vnni": "-mno-avx512vnni"}   # (bf16 kernels, int8 kernels)
CFLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-Wl,--no-undefined")
LIBS = ("-lmvec", "-lm")                 # glibc's vector erff / expf (GELU, softmax)
SOURCE = Path(__file__).with_name("native_decode.c")
ABI = 8                                  # parco_abi() of a source this module can drive
NB = 64                                  # column block of the packed weights (as in the C file)

_log = logging.getLogger(__name__)
_LOCK = threading.Lock()
_STATE: dict = {}                        # "kernels": Kernels | None, "status": str


def cache_dir() -> Path:
    env = os.environ.get(NATIVE_CACHE_ENV)
    return Path(env) if env else cbuild.cache_root() / "native"


def _cpuinfo() -> list[str] | None:
    """The "model name" and "flags" lines of /proc/cpuinfo (None where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            return [ln for ln in f if ln.startswith(("model name", "flags"))]
    except OSError:
        return None


def _cpu_id() -> str:
    """The CPU's model and feature flags (``-march=native`` builds for exactly these)."""
    lines = _cpuinfo()
    return "".join(sorted(set(lines))) if lines is not None else f"{platform.machine()} {platform.processor()}"


def cpu_has_avx512() -> bool:
    """Whether this CPU has AVX-512F, which every kernel needs (read from /proc/cpuinfo; off Linux: False)."""
    return any(ln.startswith("flags") and "avx512f" in ln.split() for ln in _cpuinfo() or [])


def _compiler_id(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout.split("\n")[0]
    except (OSError, subprocess.SubprocessError):
        return cc


def _flags() -> tuple[str, ...]:
    without = [f.strip().lower() for f in os.environ.get(NATIVE_WITHOUT_ENV, "").split(",") if f.strip()]
    bad = [f for f in without if f not in FEATURES]
    if bad:
        raise ParcoError(f"${NATIVE_WITHOUT_ENV} names {bad}; expected a comma-separated subset of {sorted(FEATURES)} "
                         "(or unset it)")
    return CFLAGS + tuple(FEATURES[f] for f in sorted(set(without)))


def _build() -> tuple["Kernels | None", str]:
    if os.environ.get(NATIVE_ENV, "").strip().lower() in ("0", "no", "off", "false"):
        return None, f"off ({NATIVE_ENV}=0)"
    flags = _flags()
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return None, f"not built on {platform.system()} {platform.machine()} (x86-64 Linux only)"
    if not cpu_has_avx512():
        return None, "not built: this CPU has no AVX-512F (the kernels need it)"
    cc = cbuild.find_compiler()
    if cc is None:
        return None, "no C compiler on PATH (set CC or install gcc)"
    src = SOURCE.read_text()
    key = cbuild.source_key(src, " ".join(flags + LIBS), _compiler_id(cc), _cpu_id())
    lib = cache_dir() / f"decode_{key}.so"
    how = "cached"
    if not lib.is_file():
        _log.info("parco: compiling the native decode kernels once into %s", lib)
        try:
            cbuild.compile_library(cc, src, flags, lib, LIBS, name="parco_decode")
        except subprocess.CalledProcessError as exc:
            err = (exc.stderr or b"").decode(errors="replace").strip().splitlines()
            first = next((ln for ln in err if "error" in ln), err[0] if err else f"exit {exc.returncode}")
            return None, f"compile failed ({first.strip()[:160]})"
        except (OSError, subprocess.SubprocessError) as exc:
            return None, f"compile failed ({type(exc).__name__}: {exc})"
        how = "compiled"
    try:
        kernels = Kernels(ctypes.CDLL(str(lib)))
    except (OSError, AttributeError) as exc:
        return None, f"load failed ({exc})"
    if kernels.abi != ABI:
        return None, f"library ABI {kernels.abi} != {ABI}"
    if kernels.i8_limits != (I8_MAX_K, I16_RANGE):
        return None, f"library int8 limits {kernels.i8_limits} != {(I8_MAX_K, I16_RANGE)}"
    isa = ", ".join([("bf16" if kernels.has_bf16 else "no AVX512-BF16"), ("int8" if kernels.has_vnni else "no AVX512-VNNI")])
    return kernels, f"{how} ({lib.name}, {isa})"


def kernels() -> "Kernels | None":
    """The loaded kernels (built at the first call of the process), or None (see ``status()``)."""
    with _LOCK:
        if "kernels" not in _STATE:
            k, why = _build()
            _STATE.update(kernels=k, status=why)
            if k is None and not why.startswith("off"):
                _log.warning("parco: native decode kernels unavailable, %s; sampling uses the torch path", why)
        return _STATE["kernels"]


def status() -> str:
    """How the kernels were obtained ("compiled ...", "cached ...") or why there are none."""
    kernels()
    return _STATE["status"]


def warn_once(key: str, message: str) -> None:
    """Log ``message`` as a warning once per process and build state (a fallback's reason)."""
    with _LOCK:
        said = _STATE.setdefault("warned", set())
        if key in said:
            return
        said.add(key)
    _log.warning(message)


def _reset_for_tests() -> None:
    with _LOCK:
        _STATE.clear()


# ----- packed weights -----------------------------------------------------------------------
@dataclass(frozen=True)
class Packed:
    """The (P, K, N) weights of one linear layer of every part, packed for the kernels."""
    w: torch.Tensor              # (P, stride) float32, bfloat16 or int8 (see native_decode.c)
    bias: torch.Tensor | None    # (P, N) float32
    K: int
    N: int
    scale: torch.Tensor | None = None   # int8: (P, N padded to NB) float32 column scales

    @property
    def stride(self) -> int:
        return self.w.shape[1]


# int8 kernels: the widest input the int32 sums hold and the int16 activation range; the C file owns them
# (``parco_i8_limits``), and a library whose values differ is not loaded
I8_MAX_K, I16_RANGE = 4096, 4095


def quantize_int8(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``w (P, K, N)`` -> int8 ``q`` and float32 ``scale (P, N)`` with ``w ~ q * scale`` per output
    column (symmetric, ``scale = max|w| / 127``; an all-zero column gets scale 1)."""
    amax = w.float().abs().amax(dim=1)
    scale = torch.where(amax > 0, amax / 127.0, torch.ones_like(amax))
    q = torch.round(w.float() / scale[:, None]).clamp_(-127, 127).to(torch.int8)
    return q, scale


def pack(w: torch.Tensor, bias: torch.Tensor | None, dtype: torch.dtype) -> Packed:
    """``w (P, K, N)`` (``y = x @ w[p] + bias[p]``) in float32, bfloat16 or int8 (per output column
    scales, ``quantize_int8``) column blocks."""
    P, K, N = w.shape
    nb = -(-N // NB)
    scale = None
    if dtype == torch.int8:
        if K > I8_MAX_K:
            raise ValueError(f"int8 packing takes input widths up to {I8_MAX_K} (int32 sums), got {K}")
        q, s = quantize_int8(w)
        wp = F.pad(q, (0, nb * NB - N))
        scale = F.pad(s, (0, nb * NB - N), value=1.0).contiguous()
    else:
        wp = F.pad(w.float(), (0, nb * NB - N)).to(dtype)
    if dtype in (torch.bfloat16, torch.int8):
        if K % 2:
            raise ValueError(f"{'bf16' if dtype == torch.bfloat16 else 'int8'} packing needs an even input width, "
                             f"got {K}")
        blocks = wp.view(P, K // 2, 2, nb, NB).permute(0, 3, 1, 4, 2)        # (P, nb, K/2, NB, 2)
    else:
        blocks = wp.view(P, K, nb, NB).permute(0, 2, 1, 3)                    # (P, nb, K, NB)
    b = None if bias is None else bias.detach().float().reshape(P, N).contiguous()
    return Packed(blocks.contiguous().reshape(P, -1), b, K, N, scale)


_F, _I, _L, _P = ctypes.c_float, ctypes.c_int, ctypes.c_long, ctypes.c_void_p


class _Lin(ctypes.Structure):
    _fields_ = [("w", _P), ("stride", _L), ("bias", _P), ("scale", _P), ("K", _I), ("N", _I)]


class LayerArgs(ctypes.Structure):
    """``layer_t`` of native_decode.c: one layer's weights (set once per plan, layer and part slice)
    and one step's activations (set per call)."""
    _fields_ = ([(n, _I) for n in ("P", "p0", "Ps", "M", "B", "n", "pos", "H", "T", "d", "wtype", "n_fuse", "paper")]
                + [(n, _F) for n in ("alpha", "eps_ln1", "eps_ln2", "eps_coord", "eps_next")]
                + [(n, _P) for n in ("ln1_g", "ln1_b", "ln2_g", "ln2_b")]
                + [(n, _Lin) for n in ("qkv", "proj", "fc", "fc2")]
                + [("coord_g", _P), ("coord_b", _P), ("fuse", _Lin * 4), ("next_g", _P), ("next_b", _P)]
                + [(n, _P) for n in ("x", "src", "kv", "out", "src_next")])


class Barrier(ctypes.Structure):
    """``parco_barrier`` of native_decode.c: where the part slices' threads meet between layers."""
    _fields_ = [("count", _I), ("gen", _I), ("n", _I), ("failed", _I)]


def _lin(p: Packed) -> _Lin:
    return _Lin(p.w.data_ptr(), p.stride, None if p.bias is None else p.bias.data_ptr(),
                None if p.scale is None else p.scale.data_ptr(), p.K, p.N)


WTYPES = {torch.float32: 0, torch.bfloat16: 1, torch.int8: 2}   # layer_t.wtype


def layer_args(P: int, p0: int, Ps: int, H: int, block: tuple, coord: tuple | None, next_norm: tuple | None,
               alpha: float, paper: bool) -> LayerArgs:
    """The fixed part of a layer call: ``block = (ln1, qkv, proj, ln2, fc, fc2)`` (LayerNorms as
    ``(g (P, d), b (P, d), eps)``, linears as ``Packed``), ``coord = (norm, [fuse Packed...])`` or None,
    ``next_norm``: the next layer's pre-fuse LayerNorm (code variant) or None."""
    ln1, qkv, proj, ln2, fc, fc2 = block
    a = LayerArgs(P=P, p0=p0, Ps=Ps, H=H, d=qkv.K, wtype=WTYPES[qkv.w.dtype], paper=int(paper),
                  alpha=alpha, eps_ln1=ln1[2], eps_ln2=ln2[2], ln1_g=ln1[0].data_ptr(), ln1_b=ln1[1].data_ptr(),
                  ln2_g=ln2[0].data_ptr(), ln2_b=ln2[1].data_ptr(), qkv=_lin(qkv), proj=_lin(proj), fc=_lin(fc),
                  fc2=_lin(fc2))
    if coord is not None:
        norm, fuse = coord
        if len(fuse) > 4:
            raise ValueError(f"the native layer runs at most 4 FuseMLP layers, got {len(fuse)}")
        a.coord_g, a.coord_b, a.eps_coord, a.n_fuse = norm[0].data_ptr(), norm[1].data_ptr(), norm[2], len(fuse)
        for j, f in enumerate(fuse):
            a.fuse[j] = _lin(f)
    if next_norm is not None:
        a.next_g, a.next_b, a.eps_next = next_norm[0].data_ptr(), next_norm[1].data_ptr(), next_norm[2]
    return a


class Kernels:
    """Typed entry points of the library; tensors are float32, contiguous, on the CPU."""

    def __init__(self, lib: ctypes.CDLL):
        self.lib = lib
        for name, args, res in [
            ("parco_abi", [], _I), ("parco_has_bf16", [], _I), ("parco_has_vnni", [], _I),
            ("parco_gemm_f32", [_I, _I, _I, _I, _P, _P, _L, _P, _I, _P, _F, _P], None),
            ("parco_gemm_bf16", [_I, _I, _I, _I, _P, _P, _L, _P, _I, _P, _F, _P], _I),
            ("parco_gemm_i8", [_I, _I, _I, _I, _P, _P, _L, _P, _L, _P, _I, _P, _F, _P], _I),
            ("parco_layernorm", [_I, _I, _I, _P, _P, _P, _F, _P], None),
            ("parco_others", [_I, _I, _I, _I, _I, _P, _P], None),
            ("parco_attend", [_I, _I, _I, _I, _I, _I, _I, _I, _I, _P, _P, _P], None),
            ("parco_layer", [ctypes.POINTER(LayerArgs)], _I),
            ("parco_layers", [ctypes.POINTER(LayerArgs), _I, ctypes.POINTER(Barrier)], _I),
            ("parco_i8_limits", [ctypes.POINTER(_I), ctypes.POINTER(_I)], _I),
        ]:
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, res
        self.abi = lib.parco_abi()
        self.has_bf16 = bool(lib.parco_has_bf16())
        self.has_vnni = bool(lib.parco_has_vnni())
        k, r = _I(), _I()
        lib.parco_i8_limits(ctypes.byref(k), ctypes.byref(r))
        self.i8_limits = (k.value, r.value)

    def runs(self, precision: str) -> str | None:
        """None where these kernels run weights of ``precision`` ("fp32", "bf16", "int8"), else why not."""
        if precision == "bf16" and not self.has_bf16:
            return "the bf16 kernels need AVX512-BF16 (not in this build)"
        if precision == "int8" and not self.has_vnni:
            return "the int8 kernels need AVX512-VNNI (not in this build)"
        return None if precision in ("fp32", "bf16", "int8") else f"no native {precision} kernels"

    def gemm(self, x: torch.Tensor, lin: Packed, p0: int, gelu: bool = False, res: torch.Tensor | None = None,
             alpha: float = 1.0) -> torch.Tensor:
        """``x (Ps, M, K)`` of parts ``p0 .. p0+Ps-1`` -> ``(Ps, M, N)``: epilogue(x @ W + b)."""
        Ps, M, K = x.shape
        y = torch.empty(Ps, M, lin.N)
        es = lin.w.element_size()
        w = lin.w.data_ptr() + p0 * lin.stride * es
        b = None if lin.bias is None else lin.bias.data_ptr() + p0 * lin.N * 4
        r = None if res is None else res.data_ptr()
        if lin.w.dtype == torch.int8:
            sstride = lin.scale.shape[1]
            rc = self.lib.parco_gemm_i8(Ps, M, K, lin.N, x.data_ptr(), w, lin.stride,
                                        lin.scale.data_ptr() + p0 * sstride * 4, sstride, b, int(gelu), r, alpha,
                                        y.data_ptr())
            if rc:
                raise MemoryError("native int8 gemm: no memory for the activation buffer") if rc == -1 else \
                    RuntimeError(f"native int8 gemm refused K={K} (even, <= {I8_MAX_K}, AVX512-VNNI build)")
        elif lin.w.dtype == torch.bfloat16:
            if self.lib.parco_gemm_bf16(Ps, M, K, lin.N, x.data_ptr(), w, lin.stride, b, int(gelu), r, alpha,
                                        y.data_ptr()):
                raise MemoryError("native bf16 gemm: no memory for the activation buffer")
        else:
            self.lib.parco_gemm_f32(Ps, M, K, lin.N, x.data_ptr(), w, lin.stride, b, int(gelu), r, alpha,
                                    y.data_ptr())
        return y

    def layernorm(self, x: torch.Tensor, g: torch.Tensor, b: torch.Tensor, eps: float, p0: int) -> torch.Tensor:
        """``x (Ps, M, D)``; ``g, b (P, D)`` of all parts (rows ``p0..`` are used)."""
        Ps, M, D = x.shape
        y = torch.empty_like(x)
        self.lib.parco_layernorm(Ps, M, D, x.data_ptr(), g.data_ptr() + p0 * D * 4, b.data_ptr() + p0 * D * 4,
                                 eps, y.data_ptr())
        return y

    def others(self, src: torch.Tensor, p0: int, Ps: int) -> torch.Tensor:
        """``src (P, M, D)`` -> ``(Ps, M, (P-1) D)``: per part the other parts' rows, canonical order."""
        P, M, D = src.shape
        out = torch.empty(Ps, M, (P - 1) * D)
        self.lib.parco_others(P, p0, Ps, M, D, src.data_ptr(), out.data_ptr())
        return out

    def layers(self, calls: list, B: int, n: int, pos: int, barrier: Barrier) -> None:
        """Several layers of one part slice in one C call: ``calls`` per layer ``(a, x, src, kv, out, nxt)``
        (``a``: the fixed ``LayerArgs``; ``x``, ``out``, ``nxt``: this slice's rows of shared buffers,
        ``src``: every part's coordination input or None). Every slice's thread calls this with the same
        ``barrier`` (``Barrier(n=threads)``); they meet after each layer but the last."""
        arr = (LayerArgs * len(calls))()
        for j, (fixed, x, src, kv, out, nxt) in enumerate(calls):
            a = arr[j]
            ctypes.memmove(ctypes.addressof(a), ctypes.addressof(fixed), ctypes.sizeof(LayerArgs))
            a.M, a.B, a.n, a.pos, a.T = x.shape[1], B, n, pos, kv.shape[4]
            a.x, a.src, a.kv, a.out = x.data_ptr(), None if src is None else src.data_ptr(), kv.data_ptr(), out.data_ptr()
            a.src_next = None if nxt is None else nxt.data_ptr()
        if self.lib.parco_layers(arr, len(calls), ctypes.byref(barrier)):
            raise RuntimeError("native decode layers failed (no memory for a scratch buffer, or a matmul the kernels "
                               "refuse); set PARCO_SAMPLER_BACKEND=torch to sample without them")

    def attend(self, qkv: torch.Tensor, kv: torch.Tensor, p0: int, B: int, n: int, pos: int) -> torch.Tensor:
        """``qkv (Ps, B*n, 3d)`` at positions ``pos..pos+n-1``; ``kv (2, P, B, H, T, hd)`` (written)."""
        Ps = qkv.shape[0]
        _, P, _, H, T, hd = kv.shape
        out = torch.empty(Ps, B * n, H * hd)
        self.lib.parco_attend(P, p0, Ps, B, n, H, hd, T, pos, qkv.data_ptr(), kv.data_ptr(), out.data_ptr())
        return out


__all__ = ["kernels", "status", "pack", "quantize_int8", "Packed", "Kernels", "Barrier", "warn_once", "NATIVE_ENV",
           "NATIVE_CACHE_ENV", "NATIVE_WITHOUT_ENV", "FEATURES"]
