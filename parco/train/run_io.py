"""A training run directory: config, metrics logs, resumable state, checkpoints.

Layout of ``<out>/``::

    train_config.json   the training arguments (JSON)
    train.csv           one row per ``log_every`` steps (step, lr, losses, ...)
    val.csv             one row per validation (step, metrics, best flag)
    state.pt            step, best metric, optimizer state, the parameter names in the optimizer's
                        order, non-persistent model buffers (e.g. the EMA codebook statistics)
                        -- torch.save, read weights_only
    last/ best/         model checkpoints (``parco.checkpoint`` directories: safetensors +
                        config.json with the model config and dataset statistics)

Only the main process writes. ``resume`` restores the weights from ``last/`` and the
optimizer, step and buffers from ``state.pt``, so a resumed run continues exactly; log rows
written after that state (a run stopped between two saves) are dropped, since those steps run again. The
optimizer state is matched to the parameters by name, so a run keeps resuming when the model
code only reorders its parameters; a state that cannot be matched (e.g. written before the
names were stored, by a model with a different parameter layout) is refused with a
``ResumeError`` saying what to do instead of being loaded into the wrong tensors.
"""
from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import torch

from parco.contract import atomic_write_bytes, save_json
from parco.errors import ParcoError
from parco.train.loop import CSVLog, RunState


class ResumeError(ParcoError):
    """``--resume`` found a state.pt that does not fit the model being trained."""


class RunDir:
    def __init__(self, out: str | Path, stage: str, train_cfg, *, is_main: bool = True):
        self.path = Path(out)
        self.stage, self.is_main = stage, is_main
        if is_main:
            self.path.mkdir(parents=True, exist_ok=True)
            cfg = dataclasses.asdict(train_cfg) if dataclasses.is_dataclass(train_cfg) else dict(train_cfg)
            save_json(self.path / "train_config.json", {"stage": stage} | cfg)
        self._train = CSVLog(self.path / "train.csv")
        self._val = CSVLog(self.path / "val.csv")

    # ----- logs -------------------------------------------------------------------------
    def log_train(self, row: dict) -> None:
        if self.is_main:
            self._train.write(row)

    def log_val(self, row: dict) -> None:
        if self.is_main:
            self._val.write(row)

    # ----- state ------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.path / "state.pt"

    def has_state(self) -> bool:
        return self.state_path.is_file() and (self.path / "last").is_dir()

    def save_state(self, state: RunState, optimizer: torch.optim.Optimizer, model: torch.nn.Module) -> None:
        if not self.is_main:
            return
        persistent = set(model.state_dict())
        extra = {k: v.detach().cpu().clone() for k, v in model.named_buffers() if k not in persistent}
        buf = io.BytesIO()
        torch.save({"step": state.step, "best": state.best, "best_step": state.best_step,
                    "optimizer": optimizer.state_dict(), "param_names": _param_names(model, optimizer),
                    "buffers": extra}, buf)
        atomic_write_bytes(self.state_path, lambda f: f.write(buf.getvalue()))

    def resume(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> RunState:
        from parco.train.ckpt import load_weights_into

        load_weights_into(self.path / "last", model)
        data = torch.load(self.state_path, map_location="cpu", weights_only=True)
        optimizer.load_state_dict(_match_names(data, _param_names(model, optimizer), self.state_path))
        buffers = dict(model.named_buffers())
        for k, v in data.get("buffers", {}).items():
            if k in buffers:
                buffers[k].copy_(v)
        if self.is_main:  # rows logged after the saved state (a run stopped between saves) come again
            for log in (self._train, self._val):
                log.drop_after(int(data["step"]))
        return RunState(int(data["step"]), float(data["best"]), int(data["best_step"]))


def _param_names(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> list[str]:
    """Names of the optimizer's parameters in its own order (all groups)."""
    names = {id(p): n for n, p in model.named_parameters()}
    return [names.get(id(p), "") for g in optimizer.param_groups for p in g["params"]]


def _match_names(data: dict, current: list[str], path: Path) -> dict:
    """``data["optimizer"]`` reindexed to the current parameter order (by stored name)."""
    opt = data["optimizer"]
    stored = data.get("param_names")
    n_stored = sum(len(g["params"]) for g in opt["param_groups"])
    hint = ("start a new run directory instead (the checkpoints in last/ and best/ still load), "
            "or resume with the code version that wrote it")
    if stored is None:
        if n_stored != len(current):
            raise ResumeError(f"{path}: optimizer state for {n_stored} parameters, the model has {len(current)} "
                              f"(written by an older model layout, without parameter names); {hint}")
        return opt
    if list(stored) == current:
        return opt
    if len(opt["param_groups"]) != 1 or sorted(stored) != sorted(current):
        missing = sorted(set(current) - set(stored))[:3]
        raise ResumeError(f"{path}: optimizer state does not match the model's parameters "
                          f"(e.g. {', '.join(missing) or 'different groups'} not in the state); {hint}")
    index = {n: i for i, n in enumerate(stored)}
    old_ids = opt["param_groups"][0]["params"]
    order = [old_ids[index[n]] for n in current]
    group = dict(opt["param_groups"][0], params=list(range(len(current))))
    state = {new: opt["state"][old] for new, old in enumerate(order) if old in opt["state"]}
    return {"state": state, "param_groups": [group]}
