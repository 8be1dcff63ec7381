"""Candidate reranking by the corpus evaluator's text match (``parco.pipeline.pick_candidate``); the text match
itself and the part-control generator that reranks are tested in test_eval_cli.py (on its synthetic world)."""
from __future__ import annotations

from parco.pipeline import BALANCE_SLACK_M, pick_candidate


def test_best_text_match_wins_among_balanced_candidates_only():
    scores = [0.10, 0.11, 0.10 + BALANCE_SLACK_M + 0.01, 1.05]   # balanced, balanced, unbalanced, short
    assert pick_candidate(scores) == 0                          # balance only: the old rule
    assert pick_candidate(scores, [0.2, 0.5, 0.1, 0.1]) == 1    # a balanced one with the better match
    assert pick_candidate(scores, [0.2, 0.3, 0.9, 0.1]) == 1    # the best match is clearly unbalanced: it loses
    assert pick_candidate(scores, [0.2, 0.3, 0.1, 0.9]) == 1    # a short clip loses too
    assert pick_candidate([0.12, 0.10], [0.4, 0.4]) == 1        # equal match: the more balanced one
    assert pick_candidate([1.11, 1.10], [0.9, 0.1]) == 0        # all short: the match decides inside the slack
