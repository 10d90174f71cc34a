"""The console's progress bar: rate and ETA from the learning phase only."""

import io

from ira.logger import Clock, ConsoleSink


def test_rate_and_eta_ignore_the_random_phase():
    sink = ConsoleSink(total_steps=10_000, progress=False, stream=io.StringIO(),
                       start_steps=5_000)
    sink.advance(1_000, now=0.0)
    assert sink.status() == "random actions until step 5000"
    sink.advance(5_000, now=1.0)  # 5000 random steps in one second
    sink.advance(5_010, now=2.0)
    assert sink.rate() is None or sink.rate() < 20  # not 4000 steps/s from the random phase
    sink.advance(5_100, now=11.0)  # then 10 steps/s while learning
    assert abs(sink.rate() - 10.0) < 1e-9
    assert "10.0 steps/s, ETA 8:10" in sink.status()  # (10000 - 5100) / 10 s


def test_status_shows_last_evaluation_and_score():
    sink = ConsoleSink(total_steps=100, progress=False, stream=io.StringIO(), start_steps=0)
    sink.progress(Clock(10, 20, 10), {"last_eval": 12.5, "score": 11.0})
    assert "last eval 12.5" in sink.status() and "score 11.0" in sink.status()


def test_rate_window_forgets_old_samples():
    sink = ConsoleSink(total_steps=10**6, progress=False, stream=io.StringIO(), start_steps=0)
    sink.advance(100, now=0.0)
    sink.advance(200, now=1.0)  # 100 steps/s at first
    t = 1.0
    for step in range(210, 2000, 10):  # then 1 step/s for far longer than the window
        t += 10.0
        sink.advance(step, now=t)
    assert abs(sink.rate() - 1.0) < 0.05


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_the_bar_keeps_redrawing_after_the_fast_random_phase():
    """tqdm's self-tuned miniters, learnt in the random phase (hundreds of steps between
    redraws), froze the bar for ~10 s at a time once learning slowed the steps down."""
    stream = _Terminal()
    sink = ConsoleSink(total_steps=100_000, stream=stream, start_steps=5_000)
    now = [sink.bar.last_print_t]
    sink.bar._time = lambda: now[0]  # tqdm's clock, simulated (no wall-clock waits)
    for step in range(50, 5_001, 50):  # 5000 random steps in half a second
        now[0] += 0.005
        sink.advance(step, now=now[0])
    before = stream.getvalue().count("\r")
    for step in range(5_001, 5_101):  # then 10 learning steps a second for 10 s
        now[0] += 0.1
        sink.advance(step, now=now[0])
    assert stream.getvalue().count("\r") - before >= 15  # about every 0.5 s
    sink.close()


def test_lines_print_through_the_bar():
    from ira.logger import print_line

    stream = _Terminal()
    sink = ConsoleSink(total_steps=100, stream=stream)
    sink.advance(10)
    sink.bar.refresh()
    print_line("error: the disk is full", stream=stream, final=True)
    out = stream.getvalue()
    assert "\nerror: the disk is full\n" in out or out.endswith("error: the disk is full\n")
    assert not out.rstrip("\n").split("\n")[-1].startswith("\r")  # the bar is not after it
    assert "step]error" not in out and "|error" not in out
