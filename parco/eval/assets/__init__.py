"""Trained evaluation networks shipped with the package (corpus evaluator, part classifier); see docs/results.md."""
from pathlib import Path

ASSETS = Path(__file__).resolve().parent
DEFAULT_EVALUATOR = ASSETS / "corpus_evaluator.safetensors"
DEFAULT_CLASSIFIER = ASSETS / "part_classifier.safetensors"
