"""Draw a training run's accuracy (Jaccard 0.25 / 0.30 / 0.35) against training time from its metrics.jsonl.

Usage: python scripts/plot_training_curve.py RUN_DIR/metrics.jsonl OUT.png
OpenCV draws it because the locked environment has no plotting library.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

WIDTH_PX, HEIGHT_PX, MARGIN_PX = 720, 420, 60
SERIES = (("0.25", (40, 40, 220)), ("0.30", (40, 160, 40)), ("0.35", (200, 120, 20)))  # BGR


def main(metrics_path: Path, out_path: Path) -> int:
    records = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    if not records:
        print(f"no records in {metrics_path}", file=sys.stderr)
        return 1
    minutes = np.array([r["elapsed_s"] / 60.0 for r in records])
    canvas = np.full((HEIGHT_PX, WIDTH_PX, 3), 255, np.uint8)
    x_max = max(float(minutes.max()), 1e-6)

    def to_px(t_min: float, accuracy: float) -> tuple[int, int]:
        x = MARGIN_PX + t_min / x_max * (WIDTH_PX - 2 * MARGIN_PX)
        y = HEIGHT_PX - MARGIN_PX - accuracy * (HEIGHT_PX - 2 * MARGIN_PX)
        return round(x), round(y)

    font = cv2.FONT_HERSHEY_SIMPLEX
    for tick in np.linspace(0.0, 1.0, 6):
        cv2.line(canvas, to_px(0, tick), to_px(x_max, tick), (225, 225, 225), 1)
        cv2.putText(canvas, f"{tick:.1f}", (8, to_px(0, tick)[1] + 4), font, 0.4, (0, 0, 0), 1)
    for tick in np.linspace(0.0, x_max, 6):
        cv2.putText(canvas, f"{tick:.0f}", (to_px(tick, 0)[0] - 8, HEIGHT_PX - MARGIN_PX + 18), font, 0.4, (0, 0, 0), 1)
    cv2.rectangle(canvas, to_px(0, 1.0), to_px(x_max, 0.0), (0, 0, 0), 1)
    cv2.putText(canvas, "training time (min)", (WIDTH_PX // 2 - 70, HEIGHT_PX - 15), font, 0.5, (0, 0, 0), 1)
    cv2.putText(canvas, "top-1 accuracy, held-out images", (MARGIN_PX, 30), font, 0.55, (0, 0, 0), 1)
    for rank, (key, colour) in enumerate(SERIES):
        points = np.array([to_px(t, r["accuracy"][key]) for t, r in zip(minutes, records, strict=True)], np.int32)
        cv2.polylines(canvas, [points], False, colour, 2, cv2.LINE_AA)
        for point in points:
            cv2.circle(canvas, tuple(int(v) for v in point), 3, colour, -1, cv2.LINE_AA)
        legend_y = MARGIN_PX + 20 + 18 * rank
        cv2.line(canvas, (WIDTH_PX - 170, legend_y - 4), (WIDTH_PX - 145, legend_y - 4), colour, 2)
        cv2.putText(canvas, f"Jaccard {key}", (WIDTH_PX - 140, legend_y), font, 0.45, (0, 0, 0), 1)
    if not cv2.imwrite(str(out_path), canvas):
        print(f"cannot write {out_path}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
