"""The README's main-job module runs an episode, prints errors and writes a GIF."""

from sb3_dacmp import demo


def test_demo_prints_errors_and_writes_a_gif(tmp_path, capsys):
    gif = tmp_path / "demo.gif"
    assert demo.main(["--steps", "12", "--gif", str(gif)]) == 0
    out = capsys.readouterr().out
    assert "e_pos [m]" in out and "ABAE=" in out
    assert len([l for l in out.splitlines() if l.strip()[:2].strip().isdigit()]) == 13
    assert gif.stat().st_size > 1000
