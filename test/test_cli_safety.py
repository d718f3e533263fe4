"""`lapnav train-descriptor` never overwrites the shipped weights unless asked (--replace-shipped)."""

from __future__ import annotations

import hashlib

from lapnav.localization.descriptor import DEFAULT_WEIGHTS
from lapnav_ros.cli.main import main


def test_train_descriptor_refuses_the_shipped_weights(tmp_path, capsys, monkeypatch):
    before = hashlib.sha256(open(DEFAULT_WEIGHTS, "rb").read()).hexdigest()
    assert main(["train-descriptor", "--sim-seeds", "100", "-o", str(DEFAULT_WEIGHTS)]) == 2
    err = capsys.readouterr().err
    assert "shipped" in err and "--replace-shipped" in err and len(err.strip().splitlines()) == 1
    assert hashlib.sha256(open(DEFAULT_WEIGHTS, "rb").read()).hexdigest() == before
    # the default output is in the working directory, not the package
    import argparse

    from lapnav_ros.cli import train_descriptor

    p = argparse.ArgumentParser()
    train_descriptor.add_arguments(p)
    assert p.parse_args([]).output == "descriptor_student.pt"
