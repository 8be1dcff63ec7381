"""``BalanceReport`` (JSON schema "BalanceReport/1") and the self-contained HTML report per clip.

JSON layout (``to_dict``): ``schema``, ``passed``, ``reason`` (one line; "ok" when passed),
``failure_kind`` / ``failure_time_s`` (first failure, null when passed), ``failures`` (every
kind found: kind, time_s, message), ``robot``, ``model_hash``, ``trajectory_hash``
(``JointTrajectory.content_hash()``, checked by the streamer), ``n_frames``, ``fps``,
``duration_s``, ``settings`` (``CheckSettings`` used), ``summary`` (scalar metrics;
``kinematic_pose``: "planned" when the kinematic check judged ``JointTrajectory.q_planned``,
"commanded" when it judged ``q``),
``kinematic`` and ``dynamic`` (time series as lists, null for undefined samples),
``tracking`` (per-joint RMS/max error [rad], base errors [m]), ``warnings`` (MuJoCo warning
counts), ``robustness`` (null, or pass rate and one row per rerun), ``mujoco_version``.
"""
from __future__ import annotations

import base64
import html
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from parco.contract import atomic_write_bytes, load_json, save_json
from parco.errors import ContractError

SCHEMA = "BalanceReport/1"
FAILURE_KINDS = ("zmp_outside_support", "fall_tilt", "fall_com_height", "fall_contact", "cop_on_edge",
                 "tracking_joint", "diverged", "robustness")


@dataclass(frozen=True)
class Failure:
    """One failure: ``kind`` (``FAILURE_KINDS``), when it started [s from frame 0], and why."""

    kind: str
    time_s: float
    message: str

    def line(self) -> str:
        return f"{self.kind} at t={self.time_s:.2f} s: {self.message}"


def _clean(obj: Any) -> Any:
    """JSON-able copy: numpy scalars/arrays to Python, NaN/inf to None."""
    if hasattr(obj, "tolist"):
        obj = obj.tolist()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


@dataclass(frozen=True)
class BalanceReport:
    passed: bool
    reason: str
    failure_kind: str | None
    failure_time_s: float | None
    failures: tuple[Failure, ...]
    robot: str
    model_hash: str
    trajectory_hash: str
    n_frames: int
    fps: float
    settings: dict
    summary: dict
    kinematic: dict
    dynamic: dict
    tracking: dict
    warnings: dict
    robustness: dict | None = None
    mujoco_version: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    def to_dict(self) -> dict:
        out = {"schema": SCHEMA, "passed": bool(self.passed), "reason": self.reason,
               "failure_kind": self.failure_kind, "failure_time_s": self.failure_time_s,
               "failures": [{"kind": f.kind, "time_s": f.time_s, "message": f.message} for f in self.failures],
               "robot": self.robot, "model_hash": self.model_hash, "trajectory_hash": self.trajectory_hash,
               "n_frames": self.n_frames, "fps": self.fps, "duration_s": self.duration_s,
               "settings": self.settings, "summary": self.summary, "kinematic": self.kinematic,
               "dynamic": self.dynamic, "tracking": self.tracking, "warnings": self.warnings,
               "robustness": self.robustness, "mujoco_version": self.mujoco_version, "extra": self.extra}
        return _clean(out)

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "<dict>") -> "BalanceReport":
        if data.get("schema") != SCHEMA:
            raise ContractError(where, f"schema is {data.get('schema')!r}, expected {SCHEMA!r}")
        required = ("passed", "reason", "trajectory_hash", "n_frames", "fps", "settings", "summary")
        missing = [k for k in required if k not in data]
        if missing:
            raise ContractError(where, f"missing fields {missing}")
        return cls(
            passed=bool(data["passed"]), reason=str(data["reason"]), failure_kind=data.get("failure_kind"),
            failure_time_s=data.get("failure_time_s"),
            failures=tuple(Failure(f["kind"], float(f["time_s"]), f["message"]) for f in data.get("failures", [])),
            robot=str(data.get("robot", "")), model_hash=str(data.get("model_hash", "")),
            trajectory_hash=str(data["trajectory_hash"]), n_frames=int(data["n_frames"]), fps=float(data["fps"]),
            settings=dict(data["settings"]), summary=dict(data["summary"]),
            kinematic=dict(data.get("kinematic") or {}), dynamic=dict(data.get("dynamic") or {}),
            tracking=dict(data.get("tracking") or {}), warnings=dict(data.get("warnings") or {}),
            robustness=data.get("robustness"), mujoco_version=str(data.get("mujoco_version", "")),
            extra=dict(data.get("extra") or {}))

    def save(self, path: str | os.PathLike) -> None:
        save_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "BalanceReport":
        return cls.from_dict(load_json(path, SCHEMA), where=str(path))


# ----------------------------------------------------------------------------- HTML report
def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(Path(path).read_bytes()).decode()}"


def _table(rows, head=("", "")) -> str:
    cells = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows)
    return f"<table><tr><th>{head[0]}</th><th>{head[1]}</th></tr>{cells}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "—" if v is None else str(v)


_CSS = ("body{font-family:system-ui,sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;"
        "margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}.pass{color:#070}"
        ".fail{color:#b00}img,video{max-width:100%;border:1px solid #ddd}.plots img{width:48%}")


def write_html(out_dir: str | os.PathLike, traj, report: BalanceReport, video: str | os.PathLike | None = None,
               plots: Mapping[str, str | os.PathLike] | None = None) -> Path:
    """Write ``out_dir/report.html``: verdict table, embedded video (MP4 or GIF) and plots (PNG, base64).

    ``plots`` maps a title to a PNG; when None the standard plots are drawn from ``report``
    (``sim.plots.plot_report``, written beside the HTML as ``plot_*.png``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if plots is None:
        from sim.plots import plot_report

        plots = plot_report(report, out)
    verdict = "PASS" if report.passed else "FAIL"
    cls = "pass" if report.passed else "fail"
    title = html.escape(getattr(traj, "text", "") or report.robot)
    rows = [("verdict", verdict), ("reason", report.reason), ("first failure", report.failure_kind),
            ("first failure time [s]", report.failure_time_s), ("robot", report.robot),
            ("frames / fps", f"{report.n_frames} / {report.fps:g}"), ("duration [s]", report.duration_s),
            ("trajectory sha256", report.trajectory_hash[:16] + "…")]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>Balance report: {title}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Balance report: {title}</h1><h2 class='{cls}' id='verdict'>{verdict}: "
             f"{html.escape(report.reason)}</h2>", _table(rows, ("item", "value"))]
    if video is not None:
        vp = Path(video)
        if vp.suffix.lower() == ".gif":
            parts.append(f"<h3>Simulation</h3><img id='video' alt='simulation' src='{_data_uri(vp, 'image/gif')}'>")
        else:
            parts.append(f"<h3>Simulation</h3><video id='video' controls loop autoplay muted "
                         f"src='{_data_uri(vp, 'video/mp4')}'></video>")
    if report.failures:
        parts.append("<h3>Failures</h3>" + _table([(f.kind, f"t={f.time_s:.2f} s: {f.message}")
                                                    for f in report.failures], ("kind", "what")))
    parts.append("<h3>Plots</h3><div class='plots'>" + "".join(
        f"<img alt='{html.escape(name)}' title='{html.escape(name)}' src='{_data_uri(Path(p), 'image/png')}'>"
        for name, p in plots.items()) + "</div>")
    parts.append("<h3>Summary</h3>" + _table(sorted(report.summary.items()), ("metric", "value")))
    if report.robustness:
        rob = report.robustness
        parts.append(f"<h3>Robustness (pass rate {rob.get('pass_rate', 0):.0%})</h3>" + _table(
            [(r["name"], "pass" if r["passed"] else f"FAIL: {r['reason']}") for r in rob.get("runs", [])],
            ("variant", "result")))
    track = report.tracking.get("joints", {})
    if track:
        parts.append("<h3>Joint tracking [rad]</h3>" + _table(
            [(j, f"rms {v['rms']:.3f}, max {v['max']:.3f}") for j, v in track.items()], ("joint", "error")))
    parts.append("<h3>Thresholds and settings</h3>" + _table(sorted(report.settings.items()), ("setting", "value")))
    warn = {k: v for k, v in report.warnings.items() if v}
    parts.append("<h3>MuJoCo warnings</h3>" + (_table(sorted(warn.items()), ("warning", "count")) if warn
                                                else "<p>none</p>"))
    parts.append(f"<p><small>MuJoCo {html.escape(report.mujoco_version)}; schema {SCHEMA}</small></p></body></html>")
    path = out / "report.html"
    atomic_write_bytes(path, lambda f: f.write("\n".join(parts).encode()))
    return path
