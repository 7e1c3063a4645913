"""save_figure: the PNG appears whole under its name, nothing temporary stays, and a failed save leaves the old file."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from rlblocks.recipes.figures import save_figure  # noqa: E402


def _fig():
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    return fig


def test_saves_a_png_through_a_temporary_name(tmp_path):
    path = tmp_path / "sub" / "curve.png"
    fig = _fig()
    assert save_figure(fig, path, dpi=50) == path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # a whole PNG file
    assert [p.name for p in path.parent.iterdir()] == ["curve.png"]  # no temporary left
    assert not plt.fignum_exists(fig.number)  # closed


def test_a_failed_save_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "curve.png"
    path.write_bytes(b"old")
    fig = _fig()

    def broken(target, **kwargs):
        with open(target, "wb") as f:
            f.write(b"half a png")
        raise OSError("disk full")

    fig.savefig = broken
    with pytest.raises(OSError, match="disk full"):
        save_figure(fig, path)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["curve.png"]
