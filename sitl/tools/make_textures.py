"""Writes the ground textures of scenery/textures/ (deterministic: run it again to get
the same files): ``python -m sitl.tools.make_textures``."""

import numpy as np
from PIL import Image

import scenery

HERE = scenery.FOLDER / "textures"


def _noise(rng, n, scale):
    """Tileable value noise, n x n, smoothed at `scale` pixels."""
    k = max(1, n // scale)
    coarse = rng.random((k, k))
    img = np.kron(coarse, np.ones((scale, scale)))[:n, :n]
    # blur with wrap-around so the texture tiles
    for _ in range(2):
        img = (
            img
            + np.roll(img, 1, 0)
            + np.roll(img, -1, 0)
            + np.roll(img, 1, 1)
            + np.roll(img, -1, 1)
        ) / 5.0
    return img


def _save(name, rgb):
    Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8), "RGB").save(HERE / name, optimize=True)


def grass(rng, n=64):
    base = np.array([95, 154, 60], dtype=float)
    fine = rng.random((n, n)) - 0.5
    mid = _noise(rng, n, 8) - 0.5
    stripes = np.where((np.arange(n) // (n // 4)) % 2 == 0, 6.0, -6.0)[None, :]  # mowing
    light = 1.0 + 0.18 * fine + 0.25 * mid
    return base[None, None, :] * light[..., None] + stripes[..., None]


def field(rng, n=128):
    colours = np.array(
        [
            [125, 140, 69],
            [150, 140, 80],
            [100, 128, 60],
            [160, 150, 95],
            [112, 120, 58],
            [135, 150, 85],
        ],
        dtype=float,
    )
    cells = 4
    pick = rng.integers(0, len(colours), (cells, cells))
    img = colours[np.kron(pick, np.ones((n // cells, n // cells), dtype=int))]
    rows = (np.arange(n) % 4 < 2)[:, None] * 8.0 - 4.0  # furrows
    shade = 1.0 + 0.10 * (rng.random((n, n)) - 0.5) + 0.15 * (_noise(rng, n, 16) - 0.5)
    img = img * shade[..., None] + rows[..., None]
    edge = np.arange(n) % (n // cells) == 0
    img[edge, :, :] = [90, 100, 50]  # hedgerows
    img[:, edge, :] = [90, 100, 50]
    return img


def forest(rng, n=64):
    base = np.array([47, 90, 42], dtype=float)
    crowns = _noise(rng, n, 4) - 0.5
    fine = rng.random((n, n)) - 0.5
    light = 1.0 + 0.6 * crowns + 0.2 * fine
    return base[None, None, :] * light[..., None]


if __name__ == "__main__":
    rng = np.random.default_rng(20240605)
    _save("grass.png", grass(rng))
    _save("field.png", field(rng))
    _save("forest.png", forest(rng))
