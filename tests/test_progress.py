import io

from offboard.progress import Progress, progress_enabled, track


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_quiet_in_pipes():
    buf = io.StringIO()
    with Progress(10, "runs", stream=buf) as bar:
        for _ in range(10):
            bar.update()
    assert buf.getvalue() == ""
    assert bar.done == 10


def test_drawn_on_a_terminal_unless_ci(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("TUBEFLIGHT_NO_PROGRESS", raising=False)
    tty = FakeTTY()
    assert progress_enabled(tty)
    with Progress(4, "runs", stream=tty) as bar:
        for _ in range(4):
            bar.update()
    assert "4/4" in tty.getvalue()
    monkeypatch.setenv("CI", "true")
    assert not progress_enabled(FakeTTY())


def test_track_yields_every_item():
    assert list(track(range(5), label="x")) == [0, 1, 2, 3, 4]
