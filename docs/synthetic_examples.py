"""Draw a few synthetic training pairs with their ground truth: docs/synthetic_examples.png.

    python docs/synthetic_examples.py
Rows are seeds; columns: left view, right view, left disparity (turbo, black = not visible in both
views: occluded or out of frame), and that visible mask (the labels of --occluded noc; the default
labels the black pixels too).
"""
import os

import numpy as np

from msdc_ext.data.io import colorize_disparity, write_png
from msdc_ext.data.synthetic import SyntheticConfig, render_stereo_pair

PATH = os.path.join(os.path.dirname(__file__), "synthetic_examples.png")


def main(seeds=(0, 1, 2, 3), path=PATH):
    config = SyntheticConfig(height=256, width=512, max_disp=192)
    rows = []
    for seed in seeds:
        pair = render_stereo_pair(seed, config)
        def bgr(image):
            return (image.permute(1, 2, 0).numpy()[..., ::-1] * 255).astype(np.uint8)
        disparity = colorize_disparity(pair["disparity"].numpy(), config.max_disp, pair["valid"].numpy())
        valid = np.repeat(pair["valid"].numpy()[..., None].astype(np.uint8) * 255, 3, axis=2)
        gap = np.full((config.height, 4, 3), 255, np.uint8)
        rows.append(np.concatenate([bgr(pair["left"]), gap, bgr(pair["right"]), gap, disparity, gap, valid], axis=1))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
    write_png(path, np.concatenate(rows[:-1], axis=0))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
