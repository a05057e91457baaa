"""Session 20's probe (eval/results/probe20_notes.md): each test is one defect a demanding user
met, asserting what they now see (the message naming the file and key, or the right result)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from bevclassic.errors import ConfigError, InputError

DATA = Path(os.environ.get("BEVCLASSIC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


# --- --set: a mapping option's values are typed, a bare `dict` option must be a mapping ---------------
@pytest.mark.parametrize("kind, name, options, message", [
    # an AttributeError traceback from the aligner's own check ('list' object has no attribute 'items')
    ("aligner", "correlation", {"class_weights": [1, 2]},
     "aligner[correlation].class_weights: expected a mapping, got [1, 2]"),
    ("aligner", "correlation", {"class_weights": "walkway"},
     "aligner[correlation].class_weights: expected a mapping, got 'walkway'"),
    # "retriever[pyramid]: could not convert string to float: 'x'" (no key); true was read as weight 1
    ("retriever", "pyramid", {"channels": {"walkway": "x"}},
     "retriever[pyramid].channels.walkway: expected a number, got 'x'"),
    ("retriever", "pyramid", {"channels": {"walkway": True}},
     "retriever[pyramid].channels.walkway: expected a number, got True"),
    ("retriever", "correlation", {"channels": {"walkway": None}},
     "retriever[correlation].channels.walkway: expected a number, got None"),
])
def test_mapping_options_are_type_checked_with_their_key(kind, name, options, message):
    from bevclassic import registry

    with pytest.raises(ConfigError) as e:
        registry.create(kind, name, options)
    assert str(e.value) == message


def test_mapping_option_values_given_as_text_numbers_are_read():
    from bevclassic import registry

    r = registry.create("retriever", "pyramid", {"channels": {"walkway": "2"}})
    assert r.config.channels["walkway"] == 2.0 and isinstance(r.config.channels["walkway"], float)
