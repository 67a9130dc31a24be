"""The status line: rich on a terminal, plain lines otherwise, JSON lines for scripts."""

from __future__ import annotations

import io
import json

from hypothesis import given
from hypothesis import strategies as hs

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


def test_line_has_every_figure_when_wide_enough():
    line = sample().line(width=200)
    for text in ("synthetic", "user 1", "in 30.0 out 29.9 fps", "solve 0.05 ms",
                 "up 90 down 180 kbit/s", "rtt 2.0 ms", "ch 3", "drops 3"):
        assert text in line


def test_line_fits_80_columns_with_and_without_a_relay():
    with_relay = sample()
    assert len(with_relay.line()) < 80
    for text in ("synthetic", "in 30.0 out 29.9 fps", "joined up 90 down 180", "drops 3"):
        assert text in with_relay.line()
    alone = st.Status(driver="demo", tracking=True, input_fps=30.0, output_fps=30.0,
                      solve_ms=0.06, channels_in_use=1)  # fmt: skip
    assert len(alone.line()) < 80 and "solve 0.06 ms" in alone.line()


@given(
    driver=hs.text(min_size=1, max_size=40), fps=hs.floats(0, 1e4), kbps=hs.floats(0, 1e7),
    drops=hs.integers(0, 10**12), state=hs.sampled_from(["", "joined", "rejoining", "unreachable"]),
    rtt=hs.none() | hs.floats(0, 1e5),
)  # fmt: skip
def test_any_figures_fit_80_columns(driver, fps, kbps, drops, state, rtt):
    status = st.Status(driver=driver, tracking=True, user=123456, input_fps=fps,
                       output_fps=fps, solve_ms=fps, net_state=state, net_out_kbps=kbps,
                       net_in_kbps=kbps, rtt_ms=rtt, channels_in_use=21,
                       drops={"x": drops})  # fmt: skip
    assert len(status.line()) < 80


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
