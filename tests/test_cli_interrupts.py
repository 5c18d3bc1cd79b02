"""Ctrl-C and SIGTERM end a ``grip`` verb with one line and the shell's status, not a
traceback, and an interrupted write leaves the earlier output whole."""

from __future__ import annotations

import argparse
import os
import signal
import time
from pathlib import Path

import pytest

from grip_lightning.cli import main as cli
from grip_lightning.util.atomic import atomic_write


def _parser_running(func):
    def build() -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog="grip")
        p.set_defaults(func=func)
        return p
    return build


def _interrupted_write(out: Path, interrupt) -> int:
    def write(tmp: Path) -> None:
        tmp.write_text("half")
        interrupt()
        tmp.write_text("never")
    atomic_write(out, write)
    return 0


def _sigterm() -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)  # the handler's exception cuts this short; without one the write goes on


def _ctrl_c() -> None:
    raise KeyboardInterrupt


@pytest.mark.parametrize("interrupt, status, line", [(_ctrl_c, 130, "grip: interrupted"),
                                                     (_sigterm, 143, "grip: terminated")])
def test_an_interrupted_verb_is_one_line_and_keeps_the_earlier_output(
        monkeypatch, tmp_path, capsys, interrupt, status, line):
    out = tmp_path / "pred.txt"
    out.write_text("earlier good output")
    monkeypatch.setattr(cli, "build_parser",
                        _parser_running(lambda args: _interrupted_write(out, interrupt)))
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main([]) == status
    assert capsys.readouterr().err.strip() == line
    assert out.read_text() == "earlier good output"
    assert [p.name for p in tmp_path.iterdir()] == ["pred.txt"]  # no temp file left
    assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back
