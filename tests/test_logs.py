"""Run logs: the tee into log.txt, live attachment, and live bars kept out of the log."""

from __future__ import annotations

import sys
from pathlib import Path

from test_progress import Stream

from tailq import logs
from tailq.progress import progress


def test_capture_tees_both_streams_and_keeps_the_log_in_the_output(tmp_path: Path, capsys):
    with logs.capture() as log:
        print("to stdout")
        print("to stderr", file=sys.stderr)
        path = log.keep_in(tmp_path)
    assert path == tmp_path / "log.txt"
    assert path.read_text() == "to stdout\nto stderr\n"
    out, err = capsys.readouterr()
    assert (out, err) == ("to stdout\n", "to stderr\n")


def test_a_log_of_an_earlier_run_is_kept(tmp_path: Path):
    (tmp_path / "log.txt").write_text("the run that made this dataset\n")
    with logs.capture() as log:
        print("a later run reusing it")
        log.keep_in(tmp_path)
    assert (tmp_path / "log.txt").read_text() == "the run that made this dataset\n"


def test_attach_streams_live(tmp_path: Path):
    with logs.capture():
        print("before")
        logs.attach(tmp_path)
        print("epoch 1")
        assert (tmp_path / "log.txt").read_text() == "before\nepoch 1\n"  # not only at the end
        print("epoch 2")
    assert (tmp_path / "log.txt").read_text() == "before\nepoch 1\nepoch 2\n"
    assert logs.attach(tmp_path) is None  # outside a capture: nothing to attach


def test_live_bar_redraws_stay_out_of_the_log(monkeypatch, tmp_path: Path):
    tty = Stream(tty=True)
    monkeypatch.setattr(sys, "stderr", tty)
    with logs.capture() as log:
        with progress("work", total=3, unit="items") as bar:
            for _ in range(3):
                bar.advance()
        print("done", file=sys.stderr)
        log.keep_in(tmp_path)
    assert "work" in tty.getvalue()  # the terminal saw the bar
    assert (tmp_path / "log.txt").read_text() == "done\n"
