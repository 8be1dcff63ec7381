"""Smoke test of the main job on the embedded model: text -> motion -> trajectory -> report -> stream."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from parco.errors import BridgeError
from parco.motion import HumanMotion
from retarget.trajectory import JointTrajectory


def test_parco_run_cli_writes_every_contract(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "parco.cli", "run", "a person waves with the right hand",
         "--out", str(out), "--length", "2", "--seed", "1"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for stage in ("generate", "cleanup", "retarget", "check", "stream", "total"):
        assert stage in proc.stdout
    assert "feet planted" in proc.stdout and "candidate" in proc.stdout
    motion = HumanMotion.load(out / "motion.npz")
    raw = HumanMotion.load(out / "motion_raw.npz")
    assert "foot-contact cleanup" in motion.source and "cleanup" not in raw.source
    assert raw.n_frames == motion.n_frames
    traj = JointTrajectory.load(out / "traj.npz")
    report = json.loads((out / "report.json").read_text())
    assert report["schema"] == "BalanceReport/1" and report["passed"] is True
    assert report["trajectory_hash"] == traj.content_hash()
    assert traj.n_frames == motion.n_frames
    # balance mode: a JointTrajectory/2 with the plan; the streamer took it, the check judged the plan
    assert traj.q_planned is not None and report["summary"]["kinematic_pose"] == "planned"
    lines = (out / "stream_log.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["schema"] == "StreamLog/1" and len(lines) > 10
    html = (out / "report.html").read_text()
    assert "PASS" in html or "pass" in html


def test_run_stops_at_first_failing_stage(tmp_path):
    def run(out):
        return subprocess.run([sys.executable, "-m", "parco.cli", "run", "a person walks", "--out", str(out),
                               "--checkpoint", str(tmp_path / "no_such_checkpoint"), "--stream", "none"],
                              capture_output=True, text=True, timeout=120)

    proc = run(tmp_path / "r" / "s")
    assert proc.returncode == 3
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "stage 'generate' failed" in err[0], proc.stderr
    # nothing was written, so the directories it made (r/ and r/s/) are gone and the message points to none
    assert not (tmp_path / "r").exists() and "outputs so far" not in err[0]
    assert f"nothing was written; {tmp_path / 'r' / 's'} was removed" in err[0]   # the banner had named it
    (tmp_path / "mine").mkdir()   # a directory the user made stays
    assert run(tmp_path / "mine").returncode == 3 and (tmp_path / "mine").is_dir()


def test_run_flags_turn_the_foot_cleanup_off():
    from parco.pipeline import build_parser

    p = build_parser("parco run")
    assert p.parse_args(["walk"]).no_foot_cleanup is False
    assert p.parse_args(["walk", "--no-foot-cleanup"]).no_foot_cleanup is True
    assert p.parse_args(["walk"]).candidates is None and p.parse_args(["walk", "--candidates", "1"]).candidates == 1
    assert p.parse_args(["walk"]).top_k is None and p.parse_args(["walk", "--top-k", "0", "--stop", "any"]).top_k == 0


@pytest.mark.parametrize("argv,needle", [(["--candidates", "0"], "whole number >= 1"),
                                         (["--candidates", "3", "--no-foot-cleanup"], "--no-foot-cleanup"),
                                         (["--greedy"], "--candidates 1"), (["--top-k", "-1"], "--top-k"),
                                         (["--temperature", "0"], "--temperature"), (["--guidance", "-2"], "--guidance")])
def test_bad_candidate_options_are_one_line_errors(tmp_path, capsys, argv, needle):
    from parco.cli import main

    assert main(["run", "a person walks", "--out", str(tmp_path / "r"), "--stream", "none"] + argv) == 2
    assert not (tmp_path / "r").exists() and needle in capsys.readouterr().err


@pytest.mark.parametrize("dropped, flags, needle", [
    (("cond_drop",), ["--guidance", "2"], "--cond-drop"),                          # guidance without null conditions
    (("mirror", "mirror_table"), ["--mirror-arms", "50"], "parco train mirror"),   # mirror coupling without a table
])
def test_a_sampling_the_checkpoint_cannot_do_fails_before_the_run_directory_exists(tmp_path, capsys, dropped, flags,
                                                                                    needle):
    """Checked against the checkpoint's config.json alone (here one without weights: they are never read)."""
    from parco.cli import main
    from parco.model_zoo import DEFAULT_DIR

    meta = json.loads((DEFAULT_DIR / "config.json").read_text())
    for key in dropped:
        meta["extra"].pop(key, None)
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "config.json").write_text(json.dumps(meta))
    argv = ["run", "a person claps", "--out", str(tmp_path / "r"), "--stream", "none", "--checkpoint",
            str(tmp_path / "ck"), *flags]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and not (tmp_path / "r").exists()


@pytest.mark.parametrize("text,argv,needle", [("   ", [], "prompt is empty"),
                                              ("a person walks", ["--length", "0.5"], "outside 1-10 s"),
                                              ("a person walks", ["--length", "nan"], "outside 1-10 s"),
                                              ("a person walks \udcff", [], "not valid UTF-8")])
def test_bad_prompt_or_length_fails_before_the_run_directory_exists(tmp_path, monkeypatch, capsys, text, argv,
                                                                    needle):
    from parco.cli import main

    monkeypatch.chdir(tmp_path)    # the default run directory is runs/<time>_<slug> under the working directory
    assert main(["run", text, "--stream", "none"] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and not (tmp_path / "runs").exists()


def test_candidates_come_from_one_seeded_batch_and_the_most_balanced_is_kept(torch_one_thread):
    from parco import pipeline

    text = "a person walks forward and waves with the left hand"
    pool = pipeline.generate_candidates(text, 3, seed=5, length_s=2.0)
    again = pipeline.generate_candidates(text, 3, seed=5, length_s=2.0)
    assert len(pool) == 3 and all(m.n_frames == 40 for m in pool)
    assert all(np.array_equal(a.joints, b.joints) for a, b in zip(pool, again))
    assert not np.array_equal(pool[0].joints, pool[1].joints)
    assert "candidate 1 of 3" in pool[1].source
    i, cleaned, rep, scores = pipeline.select_candidate(pool)
    assert scores[i] == min(scores) and rep.support_distance_m == scores[i]
    assert "foot-contact cleanup" in cleaned.source and f"candidate {i} of 3" in cleaned.source
    # a candidate shorter than MIN_CANDIDATE_S is ranked after every full-length one
    short = dataclasses.replace(pool[0], joints=pool[0].joints[:8], features=pool[0].features[:8])
    j, _, _, scores = pipeline.select_candidate([short] + pool[1:])
    assert j != 0 and scores[0] >= 1.0
    with pytest.raises(BridgeError):
        pipeline.generate(text, candidates=2, clean_feet=False)
