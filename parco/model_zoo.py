"""Ready-to-use text-to-motion models: the embedded default and any checkpoint directory.

``load_default()`` loads the checkpoint shipped inside the package
(``parco/assets/default/``, trained on the embedded procedural corpus with MiniLM; see
docs/training.md) and returns a ``TextToMotion``::

    model = parco.load_default()
    motion = model.generate("a person waves with the right hand", seed=0, length_s=4.0)

``TextToMotion.generate`` validates the prompt (``clean_prompt``), encodes it with the
checkpoint's text encoder (or takes a precomputed condition), samples tokens with
``parco.sampling.sample`` (categorical by default, seeded; greedy on request), decodes
them with the part VQ-VAE decoders, merges the parts, de-normalises and recovers joint
positions -> ``HumanMotion`` (SMPL-22, y up, metres, 20 fps). No network access.
"""
from __future__ import annotations

import dataclasses

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parco.errors import ParcoError

DEFAULT_DIR = Path(__file__).resolve().parent / "assets" / "default"
MAX_PROMPT_CHARS = 1000  # longer prompts are cut at a word boundary (with a warning)
MIN_LENGTH_S, MAX_LENGTH_S = 1.0, 10.0
FPS = {"humanml3d": 20.0, "kit": 12.5}
# the sampler's stop rules (``parco.sampling.sample``); ``parco generate``, ``parco run`` and ``TextToMotion`` use the
# checkpoint's recommended one (``extra["stop"]``, ``Sampling.resolve``), DEFAULT_STOP (the official rule) when it names
# none; ``parco eval`` keeps the official rule unless told (docs/results.md, "Session 3" and "Session 8")
STOP_RULES = ("any", "mean")
DEFAULT_STOP = "any"
# the official sampler's values of the settings a checkpoint may recommend otherwise (``Sampling.resolve``)
OFFICIAL_SAMPLING = {"top_k": 0, "stop": DEFAULT_STOP, "guidance": 1.0, "contrast": 0.0, "mirror": 0.0}


class PromptError(ParcoError):
    """The prompt or a generation option is unusable (empty, not UTF-8, length out of range)."""


def clean_prompt(text) -> tuple[str, str | None]:
    """Validated prompt and an optional warning. Raises ``PromptError`` for unusable input.

    * bytes must be UTF-8; str must not hold undecodable bytes (surrogate escapes from argv);
    * empty or whitespace-only -> error; whitespace is collapsed;
    * more than ``MAX_PROMPT_CHARS`` characters -> cut at a word boundary, with a warning;
    * any language is accepted (the encoder's tokenizer handles it; results are only
      meaningful for English motion descriptions).
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise PromptError(f"prompt is not valid UTF-8 (byte {exc.start}); pass UTF-8 text") from None
    if not isinstance(text, str):
        raise PromptError(f"prompt must be text, got {type(text).__name__}")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise PromptError(f"prompt is not valid UTF-8 (undecodable byte at character {exc.start}); "
                          "pass UTF-8 text") from None
    text = " ".join(text.split())
    if not text:
        raise PromptError("prompt is empty; describe a motion, e.g. \"a person waves with the right hand\"")
    warning = None
    if len(text) > MAX_PROMPT_CHARS:
        cut = text[:MAX_PROMPT_CHARS].rsplit(" ", 1)[0] or text[:MAX_PROMPT_CHARS]
        warning = f"prompt has {len(text)} characters; using the first {len(cut)} (limit {MAX_PROMPT_CHARS})"
        text = cut
    return text, warning


def check_length(length_s: float | None) -> float | None:
    """A requested duration [s] as a float (None = let the model decide); ``PromptError`` outside 1-10 s."""
    if length_s is None:
        return None
    try:
        length_s = float(length_s)
    except (TypeError, ValueError):
        raise PromptError(f"length must be a number of seconds, got {length_s!r}") from None
    if not (np.isfinite(length_s) and MIN_LENGTH_S <= length_s <= MAX_LENGTH_S):
        raise PromptError(f"length {length_s} s is outside {MIN_LENGTH_S:g}-{MAX_LENGTH_S:g} s")
    return length_s


def length_tokens(length_s: float | None, fps: float, rate: int, max_tokens: int) -> int | None:
    """Requested duration [s] -> tokens per part (None = let the model decide)."""
    length_s = check_length(length_s)
    if length_s is None:
        return None
    return int(min(max(round(length_s * fps / rate), 1), max_tokens))


def add_sampling_arguments(parser, official: bool = False) -> None:
    """The sampling flags shared by ``parco generate`` and ``parco eval`` (argparse parser or group); read them with
    ``Sampling.from_args``. ``--top-k``, ``--stop``, ``--guidance``, ``--side-contrast``, ``--draw-guidance``,
    ``--draw-tokens`` and ``--mirror-arms`` default to None: the checkpoint's recommendation, or with ``official`` the
    official sampler's value (``Sampling.resolve``)."""
    said = (lambda off, rec: f"Default: {off} (official)") if official else \
        (lambda off, rec: f"Default: the checkpoint's recommended {rec} ({off} when it names none)")
    parser.add_argument("--greedy", action="store_true", help="argmax decoding instead of categorical sampling")
    parser.add_argument("--top-k", type=int, default=None, metavar="K",
                        help="categorical sampling from the K most likely ids only (0 = from every id). "
                             + said("0", "K"))
    parser.add_argument("--temperature", type=float, default=1.0, help="categorical sampling temperature (> 0)")
    parser.add_argument("--stop", default=None, choices=list(STOP_RULES),
                        help="stop rule: any (official: a sample ends when any part draws End) or mean (one End "
                             "draw per step from the part-averaged End probability; parco.sampling.sample). "
                             + said(DEFAULT_STOP, "rule"))
    parser.add_argument("--guidance", type=float, default=None, metavar="S",
                        help="classifier-free guidance scale (1 = off, the official sampler; needs a model trained "
                             "with --cond-drop). " + said("1", "scale"))
    parser.add_argument("--side-contrast", type=float, default=None, metavar="M", dest="contrast",
                        help="push each sample away from the left-right mirror image of its prompt by M (0 = off; "
                             "not in the paper; a prompt that names no side is unchanged). " + said("0", "scale"))
    parser.add_argument("--draw-guidance", type=float, default=None, metavar="W", dest="draw",
                        help="draw among the top-k candidates that --guidance and --side-contrast pick with their "
                             "odds at guidance W instead (lower W keeps more of the model's variety; not in the "
                             "paper; categorical sampling with --top-k only). "
                             + said("the guidance scale", "W"))
    parser.add_argument("--draw-tokens", type=int, default=None, metavar="N",
                        help="--draw-guidance weighs the first N tokens only (the motion's first 4N frames; 50 = "
                             "every token); later tokens draw at --guidance. " + said("every token", "N"))
    parser.add_argument("--mirror-arms", type=float, default=None, metavar="S", dest="mirror",
                        help="draw the two arms' codes jointly, favouring mirror-image pairs by S, for prompts whose "
                             "arm clauses all name both arms ('waves both hands', 'claps'; parco.mirror; 0 = off; "
                             "not in the paper; categorical sampling only). " + said("0", "scale"))


def check_guidance(guidance: float | None, flag: str = "--guidance", off: str = "1 = off") -> None:
    """One-line ``PromptError`` unless ``guidance`` (the value of ``flag``) is None or a finite scale >= 0."""
    from parco.sampling import guidance_ok  # the sampler owns the rule (torch is loaded to sample anyway)

    if guidance is not None and not guidance_ok(guidance):
        raise PromptError(f"{flag} must be a finite scale >= 0 ({off}), got {guidance}")


@dataclass(frozen=True)
class Sampling:
    """How tokens are drawn (``parco.sampling.sample``'s options), as one value from the flags (``from_args``)
    through ``TextToMotion``, ``parco run`` and the evaluation's ``CheckpointGenerator``.

    ``top_k``, ``stop``, ``guidance``, ``contrast`` and ``mirror`` left None are filled by ``resolve``: with the
    checkpoint's recommendation (``extra["top_k" | "stop" | "guidance" | "contrast" | "mirror"]``, recorded when a
    model is shipped: docs/training.md), or with ``official=True`` with the official sampler's values (every id, stop
    rule "any", guidance 1, no contrast, no mirror coupling), which ``parco eval`` uses unless told. ``top_k`` 0 =
    sample from every id.
    ``contrast`` (side contrast, 0 = off): the sampler's ``contrast`` scale with the condition of the prompt's
    left-right mirror image (``parco.text.swap_left_right``) as the negative (``conditions``). ``mirror`` (0 = off):
    the scale of the sampler's paired arm draws for the prompts ``parco.text.arms_mirrored`` picks (``parco.mirror``;
    categorical sampling only, greedy decoding ignores it). ``draw`` (draw guidance): the guidance scale the draw
    among the top-k candidates weighs them with (the sampler's ``draw_guidance``); left None it is the
    checkpoint's ``extra["draw"]`` when top-k is not 0, else (and with ``official=True``) the guidance scale, the
    plain guided draw; a value other than the guidance scale needs top-k >= 1 (greedy decoding ignores it).
    ``draw_tokens``: ``draw`` weighs the first ``draw_tokens`` tokens only; left None it is the checkpoint's
    ``extra["draw_tokens"]``, else (also when resolved) None: every token (50 or more: every token too, a motion has
    at most 50). Values are checked on construction (one-line ``PromptError``)."""

    greedy: bool = False
    top_k: int | None = None
    temperature: float = 1.0
    stop: str | None = None
    guidance: float | None = None
    contrast: float | None = None
    mirror: float | None = None
    draw: float | None = None
    draw_tokens: int | None = None

    def __post_init__(self):
        if self.top_k is not None and (isinstance(self.top_k, bool) or not isinstance(self.top_k, (int, np.integer))
                                       or self.top_k < 0):
            raise PromptError(f"--top-k must be an integer >= 0 (0 = every id), got {self.top_k!r}")
        try:
            ok = bool(np.isfinite(self.temperature) and self.temperature > 0)
        except TypeError:
            ok = False
        if not ok:
            raise PromptError(f"--temperature must be a number > 0, got {self.temperature!r}")
        if self.stop is not None and self.stop not in STOP_RULES:
            raise PromptError(f"--stop is {self.stop!r}; expected one of {', '.join(STOP_RULES)}")
        check_guidance(self.guidance)
        check_guidance(self.contrast, "--side-contrast", "0 = off")
        check_guidance(self.mirror, "--mirror-arms", "0 = off")
        check_guidance(self.draw, "--draw-guidance", "the guidance scale = the plain draw")
        from parco.sampling import draw_tokens_ok  # the sampler owns the rule

        n = int(self.draw_tokens) if isinstance(self.draw_tokens, np.integer) else self.draw_tokens
        if n is not None and not draw_tokens_ok(n):
            raise PromptError(f"--draw-tokens must be an integer >= 0, got {self.draw_tokens!r}")
        # plain Python numbers (numpy scalars are accepted and converted)
        object.__setattr__(self, "temperature", float(self.temperature))
        for key in ("top_k", "draw_tokens"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, int(getattr(self, key)))
        for key in ("guidance", "contrast", "mirror", "draw"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, float(getattr(self, key)))

    @classmethod
    def from_args(cls, args) -> "Sampling":
        """The flags of ``add_sampling_arguments`` (checked)."""
        return cls(greedy=bool(args.greedy), top_k=args.top_k, temperature=float(args.temperature), stop=args.stop,
                   guidance=args.guidance, contrast=getattr(args, "contrast", None),
                   mirror=getattr(args, "mirror", None), draw=getattr(args, "draw", None),
                   draw_tokens=getattr(args, "draw_tokens", None))

    @property
    def resolved(self) -> bool:
        return None not in (self.top_k, self.stop, self.guidance, self.contrast, self.mirror, self.draw)

    @property
    def draw_scale(self) -> float | None:
        """The draw-guidance scale the sampler is given: None for the plain guided draw (draw unset or at the
        guidance scale, no tokens weighed, or greedy decoding)."""
        return None if self.greedy or self.draw in (None, self.guidance) or self.draw_tokens == 0 else self.draw

    def resolve(self, extra: dict | None, name: str = "", official: bool = False) -> "Sampling":
        """Every None filled (see the class doc). ``PromptError`` when guidance other than 1 is asked of a model
        trained without null conditions (``extra["cond_drop"]`` absent or 0), mirror coupling of one without a mirror
        table (``extra["mirror_table"]`` absent), or the checkpoint's recommendation is unusable."""
        extra = extra or {}
        where = f"{name or 'the checkpoint'}'s extra"
        recommended = {} if official else extra
        if self.guidance is not None:
            guidance = float(self.guidance)
            if guidance != 1.0 and not float(extra.get("cond_drop", 0.0)) > 0:
                raise PromptError(f"guidance {guidance:g} needs a model trained with null conditions (parco train t2m "
                                  f"--cond-drop); {name or 'this checkpoint'} was not (use --guidance 1)")
        else:
            guidance = float(recommended.get("guidance", OFFICIAL_SAMPLING["guidance"]))
        stop = self.stop if self.stop is not None else str(recommended.get("stop", OFFICIAL_SAMPLING["stop"]))
        if stop not in STOP_RULES:
            raise PromptError(f'{where}["stop"] is {stop!r}; expected one of {", ".join(STOP_RULES)}')
        top_k = self.top_k if self.top_k is not None else recommended.get("top_k", OFFICIAL_SAMPLING["top_k"])
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 0:
            raise PromptError(f'{where}["top_k"] is {top_k!r}; expected an integer >= 0')
        from parco.sampling import draw_tokens_ok, guidance_ok  # the sampler owns the rules

        def scale(key: str, value):
            """``value`` (given, or ``extra[key]``) checked as a scale (a bool is not one)."""
            if isinstance(value, bool) or not guidance_ok(value):
                raise PromptError(f'{where}["{key}"] is {value!r}; expected a finite number >= 0')
            return float(value)

        contrast = scale("contrast", self.contrast if self.contrast is not None else
                         recommended.get("contrast", OFFICIAL_SAMPLING["contrast"]))
        mirror = scale("mirror", self.mirror if self.mirror is not None else
                       recommended.get("mirror", OFFICIAL_SAMPLING["mirror"]))
        if mirror and not extra.get("mirror_table"):     # written with the table by `parco train mirror`
            raise PromptError(f"mirror coupling {mirror:g} needs a checkpoint with a mirror table (parco train mirror "
                              f"--data DIR --checkpoint CKPT); {name or 'this checkpoint'} has none (use --mirror-arms 0)")
        # a recommended draw weighs top-k candidates: with every id (top-k 0) the draw is the plain one
        draw = scale("draw", self.draw if self.draw is not None else
                     recommended.get("draw", guidance) if top_k else guidance)
        draw_tokens = self.draw_tokens if self.draw_tokens is not None else recommended.get("draw_tokens")
        if draw_tokens is not None and not draw_tokens_ok(draw_tokens):
            raise PromptError(f'{where}["draw_tokens"] is {draw_tokens!r}; expected an integer >= 0')
        if draw != guidance and not top_k and not self.greedy:
            raise PromptError(f"--draw-guidance {draw:g} weighs the top-k candidates of the guided draw; "
                              f"it needs --top-k >= 1 (or --draw-guidance {guidance:g}, the guidance scale)")
        return dataclasses.replace(self, top_k=top_k, stop=stop, guidance=guidance, contrast=contrast, mirror=mirror,
                                   draw=draw, draw_tokens=draw_tokens)

    def options(self) -> dict:
        """``parco.sampling.sample`` keywords (a resolved value only) but the conditions: those come from
        ``conditions``, which gives the negative one that a contrast other than 0 needs and the paired arm draws of
        ``mirror``."""
        if not self.resolved:
            raise ValueError(f"{self} is not resolved (Sampling.resolve)")
        draw = self.draw_scale
        return {"greedy": self.greedy, "top_k": self.top_k or None, "temperature": self.temperature,
                "stop": self.stop, "guidance": self.guidance, "contrast": self.contrast, "draw_guidance": draw,
                "draw_tokens": self.draw_tokens if draw is not None else None}

    def conditions(self, encoder, texts, repeat: int = 1, pairs: tuple = ()) -> dict:
        """``{"cond": (B, dim), "negative": (B, dim) or None, "coupling": Coupling or None}`` for
        ``parco.sampling.sample``: the encoded ``texts`` (float32), each row ``repeat`` times; with a contrast other
        than 0 the encoded left-right mirror images (only those that differ from their prompt are encoded again);
        with a mirror scale other than 0 (categorical sampling) the paired arm draws of the prompts that
        ``parco.text.arms_mirrored`` picks, from the checkpoint's mirror ``pairs`` (``parco.mirror.pairs_of``; a
        one-line error when it has none)."""
        import torch

        from parco.mirror import coupling
        from parco.text import swap_left_right

        texts = list(texts)
        cond = torch.as_tensor(encoder.encode(texts), dtype=torch.float32)
        negative = None
        if self.contrast:
            mirrored = [swap_left_right(t) for t in texts]
            changed = [i for i, (a, b) in enumerate(zip(texts, mirrored)) if a != b]
            negative = cond.clone()
            if changed:
                negative[changed] = torch.as_tensor(encoder.encode([mirrored[i] for i in changed]),
                                                    dtype=torch.float32)
            negative = negative.repeat_interleave(repeat, 0)
        try:
            paired = coupling(pairs, texts, self.mirror, repeat) if self.mirror and not self.greedy else None
        except ParcoError as exc:
            raise PromptError(str(exc)) from None
        return {"cond": cond.repeat_interleave(repeat, 0), "negative": negative, "coupling": paired}

    def label(self) -> str:
        """What differs from the official sampler, e.g. "guidance 3, stop mean, top-k 10" ("" when nothing; top-k and
        temperature only for categorical sampling, greedy decoding ignores them)."""
        draws = not self.greedy
        draw = "" if self.draw_scale is None else \
            f"draw guidance {self.draw:g}" + ("" if self.draw_tokens is None else f" for {self.draw_tokens} tokens")
        parts = [f"guidance {self.guidance:g}" if self.guidance not in (None, 1.0) else "",
                 f"stop {self.stop}" if self.stop not in (None, DEFAULT_STOP) else "",
                 f"top-k {self.top_k}" if self.top_k and draws else "",
                 f"side contrast {self.contrast:g}" if self.contrast else "",
                 f"mirror arms {self.mirror:g}" if self.mirror and draws else "",
                 draw,
                 f"temperature {self.temperature:g}" if self.temperature != 1.0 and draws else ""]
        return ", ".join(p for p in parts if p)


def fresh_seed() -> int:
    """A random sampling seed in [0, 2^31) for a call that was given none (it is reported, so it can be reused)."""
    return int(np.random.SeedSequence().entropy % (2 ** 31))


@dataclass
class Generation:
    """Everything one ``generate`` call produced (``TextToMotion.generate_full``)."""

    motion: object                 # HumanMotion
    tokens: dict[str, np.ndarray]  # part name -> (L,) code ids
    seed: int | None
    timings: dict[str, float] = field(default_factory=dict)
    candidate: int | None = None   # index of the kept sample when several were ranked (``parco generate --candidates``)
    match: list | None = None      # every candidate's text match then (``parco.pipeline.candidate_match``)
    sampling: "Sampling | None" = None   # the resolved sampling used (no contrast or mirror for a precomputed cond)


class TextToMotion:
    """A loaded checkpoint (VQ-VAE + transformer + statistics + text encoder)."""

    def __init__(self, ckpt, encoder=None, name: str = ""):
        if ckpt.transformer is None or ckpt.vqvae is None or ckpt.mean is None:
            raise ParcoError(f"{name or 'checkpoint'}: a generation checkpoint needs a VQ-VAE, a transformer "
                             "and statistics (use RUN/best of `parco train t2m` or `parco convert-official`)")
        self.ckpt, self.name = ckpt, name
        self.vq, self.transformer = ckpt.vqvae.eval(), ckpt.transformer.eval()
        self.dataset = ckpt.dataset
        self.fps = FPS.get(self.dataset, 20.0)
        self._encoder = encoder
        from parco.mirror import pairs_of

        self.pairs = pairs_of(ckpt.extra_tensors, self.transformer.part_names)   # mirror tables (parco.mirror)

    @property
    def cond_dim(self) -> int:
        return self.transformer.cfg.cond_dim

    @property
    def encoder(self):
        if self._encoder is None:
            from parco.text import build_text_encoder

            self._encoder = build_text_encoder(self.ckpt.text_encoder or {"kind": "clip", "side": False})
        return self._encoder

    def condition(self, text: str):
        return self.conditions(text, Sampling(contrast=0.0))["cond"]

    def conditions(self, text: str, how: Sampling, repeat: int = 1) -> dict:
        """``Sampling.conditions`` of one prompt with this checkpoint's encoder, its size checked."""
        out = how.conditions(self.encoder, [text], repeat, self.pairs)
        if out["cond"].shape[1] != self.cond_dim:
            raise ParcoError(f"text encoder gives {out['cond'].shape[1]} values, the transformer expects "
                             f"{self.cond_dim}")
        return out

    def sampling(self, sampling: Sampling | None = None) -> Sampling:
        """What a call with ``sampling`` samples with: its None fields filled with this checkpoint's recommended
        top-k, stop rule, guidance scale and side contrast (``Sampling.resolve``; ``None``: all of them)."""
        return (sampling or Sampling()).resolve(self.ckpt.extra, self.name)

    def generate(self, text: str, *, seed: int | None = None, length_s: float | None = None,
                 sampling: Sampling | None = None) -> object:
        """Prompt -> ``HumanMotion`` (categorical sampling, reproducible for a given seed)."""
        return self.generate_full(text, seed=seed, length_s=length_s, sampling=sampling).motion

    def generate_full(self, text, *, seed: int | None = None, length_s: float | None = None, cond=None,
                      sampling: Sampling | None = None) -> Generation:
        """One sample of ``text`` (or of the condition vector ``cond``, the text then only labels it) with
        tokens, seed and a timing split. ``sampling``: how (None fields, or None: the checkpoint's recommendation;
        ``TextToMotion.sampling``); a precomputed ``cond`` samples without side contrast or mirror coupling (they
        need the prompt)."""
        import torch

        text, warning = clean_prompt(text) if cond is None else (str(text or ""), None)
        if warning:
            warnings.warn(warning, stacklevel=2)
        n_tok, how = self._length_and_sampling(length_s, sampling)
        timings = {}
        t0 = time.perf_counter()
        if cond is None:
            conds = self.conditions(text, how)
        else:
            cond = torch.as_tensor(np.asarray(cond, np.float32)).reshape(1, -1)
            if cond.shape[1] != self.cond_dim:
                raise PromptError(f"text feature has {cond.shape[1]} values; this checkpoint expects {self.cond_dim}")
            how = dataclasses.replace(how, contrast=0.0, mirror=0.0)
            conds = {"cond": cond, "negative": None, "coupling": None}
        timings["encode_text_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        res, seed = self._sample(conds, n_tok, how, seed)
        timings["sample_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ids = res.decode_ids(0)
        motion = self._decode(ids, text, seed, how)
        timings["decode_s"] = time.perf_counter() - t0
        tokens = {name: ids[name][0].numpy() for name in res.part_names}
        return Generation(motion, tokens, seed, timings, sampling=how)

    def generate_batch(self, text: str, n: int, *, seed: int | None = None, length_s: float | None = None,
                       sampling: Sampling | None = None) -> list:
        """``n`` ``HumanMotion`` samples of one prompt from one batched sampling call (categorical,
        reproducible for a given seed; sample 0 is not ``generate(seed=...)``: the batch draws its own stream).
        ``sampling``: as for ``generate_full`` (greedy is refused: the samples would be identical)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise PromptError(f"number of samples must be an integer >= 1, got {n!r}")
        if sampling is not None and sampling.greedy:
            raise PromptError("several samples of one prompt need categorical sampling, not greedy")
        text, warning = clean_prompt(text)
        if warning:
            warnings.warn(warning, stacklevel=2)
        n_tok, how = self._length_and_sampling(length_s, sampling)
        res, seed = self._sample(self.conditions(text, how, repeat=n), n_tok, how, seed)
        out = []
        for b in range(n):
            m = self._decode(res.decode_ids(b), text, seed, how)
            out.append(dataclasses.replace(m, source=m.source[:-1] + f", candidate {b} of {n})"))
        return out

    def _length_and_sampling(self, length_s: float | None, sampling: Sampling | None) -> tuple[int | None, Sampling]:
        """Requested length in tokens (None: the model decides) and the resolved sampling; checked before any work."""
        return length_tokens(length_s, self.fps, self.vq.cfg.rate, self.transformer.cfg.max_tokens), \
            self.sampling(sampling)

    def _sample(self, conds: dict, n_tok: int | None, how: Sampling, seed: int | None):
        """``parco.sampling.sample`` of ``conds`` (``Sampling.conditions``) at the requested length; categorical draws
        from ``seed`` (a fresh one when None, returned). Returns (result, seed or None when greedy)."""
        import torch

        from parco.sampling import sample

        gen = None
        if not how.greedy:
            seed = int(seed) if seed is not None else fresh_seed()
            gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            res = sample(self.transformer, **conds, generator=gen,
                         max_tokens=n_tok if n_tok is not None else self.transformer.cfg.max_tokens,
                         min_tokens=n_tok or 0, **how.options())
        return res, (None if how.greedy else seed)

    def _decode(self, ids, text: str, seed, how: Sampling):
        import torch

        from parco.features import decode
        from parco.motion import HumanMotion
        from parco.train.source import merge_parts

        with torch.no_grad():
            parts = self.vq.decode(ids)
        merged = merge_parts({k: v[0].numpy() for k, v in parts.items()}, self.dataset, self.vq.cfg.parts)
        feats = merged * self.ckpt.std + self.ckpt.mean  # (T, D) de-normalised
        joints = decode(feats, self.dataset)
        skeleton = "smpl22" if self.dataset == "humanml3d" else "mmm21"
        label = how.label()
        source = (f"parco generate ({self.name or 'checkpoint'}, " + (f"seed {seed}" if seed is not None else "greedy")
                  + (f", {label}" if label else "") + ")")
        return HumanMotion(joints=joints, fps=self.fps, skeleton=skeleton, text=text, features=feats, source=source)


def load_checkpoint(path, *, clip_dir=None) -> TextToMotion:
    """A ``TextToMotion`` from a checkpoint directory (``parco train t2m`` or ``parco convert-official``)."""
    from parco.train.ckpt import load_bundle

    ckpt = load_bundle(path, need_transformer=True)
    encoder = None
    if clip_dir is not None and (ckpt.text_encoder or {}).get("kind") == "clip":
        from parco.text import build_text_encoder

        encoder = build_text_encoder(ckpt.text_encoder, clip_dir=clip_dir)
    return TextToMotion(ckpt, encoder, name=str(path))


def load_default() -> TextToMotion:
    """The embedded default model shipped in ``parco/assets/default``."""
    if not (DEFAULT_DIR / "config.json").is_file():
        raise ParcoError(f"{DEFAULT_DIR}: the embedded default checkpoint is missing from this installation; "
                         "reinstall parco-bridge or pass --checkpoint DIR")
    model = load_checkpoint(DEFAULT_DIR)
    model.name = "default"
    return model


__all__ = ["TextToMotion", "Generation", "load_default", "load_checkpoint", "clean_prompt", "PromptError"]
