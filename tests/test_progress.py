"""The progress bar: counts, the time left from the throughput, terminal and plain output."""

from __future__ import annotations

import io

from oed.io.progress import ProgressBar, format_seconds


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_format_seconds():
    assert format_seconds(0) == "0:00"
    assert format_seconds(59.4) == "0:59"
    assert format_seconds(61) == "1:01"
    assert format_seconds(3725) == "1:02:05"
    assert format_seconds(-3) == "0:00"


def test_time_left_is_remaining_tasks_over_throughput():
    clock = FakeClock()
    bar = ProgressBar(6, stream=io.StringIO(), tty=False, clock=clock)
    assert bar.seconds_left() is None  # nothing finished: no estimate
    clock.now += 10.0
    bar.update(done=1, failed=1, running=2)  # 2 finished in 10 s: 5 s per task, 4 to go
    assert bar.seconds_left() == 20.0
    assert bar.status() == "1/6 done, 1 failed, 2 running, 0:20 left"
    clock.now += 10.0
    bar.update(done=5, failed=1, running=0)
    assert bar.status() == "5/6 done, 1 failed, 0 running, 0:20 in all"


def test_plain_output_prints_one_line_per_change():
    stream = io.StringIO()
    clock = FakeClock()
    bar = ProgressBar(3, stream=stream, tty=False, label="study", clock=clock)
    bar.update(running=2)
    bar.update(running=2)  # no change, no line
    bar.tick()  # ticks move a terminal bar only
    clock.now += 3.0
    bar.update(done=1, running=2)
    bar.message("task b failed: boom")
    bar.update(done=1, failed=1, running=1)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert lines == [
        "study: 0/3 done, 2 running",
        "study: 1/3 done, 2 running, 0:06 left",
        "task b failed: boom",
        "study: 1/3 done, 1 failed, 1 running, 0:02 left",  # 1 left at 1.5 s a task, to the second
    ]
    assert "\r" not in stream.getvalue()


def test_terminal_bar_redraws_in_place_and_keeps_messages_whole():
    stream = io.StringIO()
    clock = FakeClock()
    bar = ProgressBar(4, stream=stream, tty=True, clock=clock, width=80)
    clock.now += 2.0
    bar.update(done=2, running=2)
    bar.message("a message")
    bar.close()
    text = stream.getvalue()
    first = text.split("\r\x1b[K")[1]
    # 2 of 4 done: half of the 40 cells of the bar are full
    assert first.startswith("[" + "#" * 20 + "-" * 20 + "] 2/4 done, 2 running, 0:02 left")
    assert "\r\x1b[Ka message\n" in text  # the bar is cleared, the message gets its own line
    assert text.endswith("\n") and text.count("\n") == 2
    assert all(len(piece) < 80 for piece in text.replace("\n", "\r").split("\r"))
