"""The demo writes a labelled grid PNG of the expected size."""

from PIL import Image

from physlit_aug.demo import GAP, LABEL_HEIGHT, TITLE_HEIGHT, run_demo


def test_demo_writes_a_grid(tmp_path) -> None:
    path = run_demo(tmp_path / "demo", n_rooms=2, n_lightings=3, size=32, seed=1)
    assert path.exists() and path.suffix == ".png"
    with Image.open(path) as image:
        columns = 1 + 2 * 3
        assert image.size == (columns * 32 + (columns + 1) * GAP,
                              TITLE_HEIGHT + 2 * (32 + LABEL_HEIGHT + GAP) + GAP)
        pixels = image.convert("RGB").getcolors(maxcolors=1 << 20)
        assert pixels is not None and len(pixels) > 200  # rendered content, not a blank canvas
