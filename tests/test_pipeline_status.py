"""The status line: rich on a terminal, plain lines otherwise, JSON lines for scripts."""

from __future__ import annotations

import io
import json

from rinions import status as st


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def sample() -> st.Status:
    return st.Status(
        driver="synthetic", tracking=True, user=1, input_fps=30.0, solve_ms=0.05,
        output_fps=29.9, net_state="joined", net_out_kbps=90.0, net_in_kbps=180.0,
        rtt_ms=2, channels_in_use=3, drops={"fps_cap": 2, "stale": 1},
    )  # fmt: skip


def test_line_has_every_figure():
    line = sample().line()
    for text in ("synthetic", "user 1", "in  30.0 fps", "solve 0.050 ms", "out  29.9 fps",
                 "up 90.0", "down 180.0", "rtt 2.0 ms", "channels 3", "drops 3"):
        assert text in line


def test_no_user_and_no_network():
    line = st.Status(driver="demo").line()
    assert "user -" in line and "net" not in line


def test_plain_sink_when_not_a_terminal_and_rate_limited():
    stream = io.StringIO()
    board = st.StatusBoard.for_options(quiet=False, json_path=None, stream=stream)
    assert [type(s) for s in board.sinks] == [st.PlainSink]
    board.show(sample())
    board.show(sample())  # within the interval: not repeated
    board.show(st.Status(driver="last"))
    assert stream.getvalue().count("synthetic") == 1 and "last" not in stream.getvalue()
    board.close()  # the held-back final figures are printed at the end
    assert stream.getvalue().count("synthetic") == 1 and "last" in stream.getvalue()


def test_rich_sink_on_a_terminal():
    stream = FakeTerminal()
    board = st.StatusBoard.for_options(quiet=False, json_path=None, stream=stream)
    assert [type(s) for s in board.sinks] == [st.RichSink]
    board.show(sample())
    board.close()
    assert "synthetic" in stream.getvalue()


def test_quiet_with_json_lines(tmp_path):
    path = tmp_path / "s.jsonl"
    board = st.StatusBoard.for_options(quiet=True, json_path=str(path), stream=io.StringIO())
    assert [type(s) for s in board.sinks] == [st.JsonLinesSink]
    board.show(sample())
    board.show(st.Status(driver="demo"))
    board.close()
    first, second = (json.loads(line) for line in path.read_text().splitlines())
    assert first["drops"] == {"fps_cap": 2, "stale": 1} and first["rtt_ms"] == 2
    assert second["driver"] == "demo" and "time" in second
