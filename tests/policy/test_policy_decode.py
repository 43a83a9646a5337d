"""The policy server's frame decode (policy_server.serving.decode_image): a JPEG is decoded at 1/2, 1/4 or
1/8 scale (libjpeg's DCT scaling) only when the model's input is at most that fraction of the frame, and the
result matches a full decode + area resize within a stated tolerance; otherwise it is exactly the full
decode + resize."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.messages import CameraFrame
from policy_server.serving import decode_image

# |reduced decode - (full decode + INTER_AREA resize)| in 8-bit levels: the two are different low-pass filters
# (the DCT's scaled inverse transform against a box filter over the full image), so they differ a little at
# sharp edges and hardly elsewhere
MEAN_TOLERANCE = 2.0
P99_TOLERANCE = 16


def _scene(seed: int, h: int = 360, w: int = 640) -> np.ndarray:
    """A camera-like BGR picture: a gradient, hard-edged shapes and some texture."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = np.linspace(40, 200, w, dtype=np.uint8)[None, :, None]
    for _ in range(25):
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(5, 60)), color, -1)
        else:
            corner = (x + int(rng.integers(5, 120)), y + int(rng.integers(5, 80)))
            cv2.rectangle(img, (x, y), corner, color, -1)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (9, 9), 3)
    return cv2.addWeighted(img, 0.8, texture, 0.2, 0)


def _frame(bgr: np.ndarray) -> tuple[CameraFrame, np.ndarray]:
    jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
    frame = CameraFrame(t_ns=1, rig="r", camera="top", encoding="jpeg", width=bgr.shape[1],
                        height=bgr.shape[0], data=jpeg)
    return frame, cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


def _reference(full_bgr: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    return cv2.cvtColor(cv2.resize(full_bgr, (hw[1], hw[0]), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


# (model input, the scale the decode may use): 1/2 of 640x360 is 320x180, 1/4 160x90, 1/8 80x45
@pytest.mark.parametrize("hw", [(180, 320), (90, 160), (64, 112), (45, 80), (36, 64)])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_reduced_decode_matches_the_full_decode_and_resize(hw: tuple[int, int], seed: int) -> None:
    frame, full = _frame(_scene(seed))
    got = decode_image(frame, hw)
    assert got.shape == (*hw, 3) and got.dtype == np.uint8
    diff = np.abs(got.astype(np.int16) - _reference(full, hw).astype(np.int16))
    assert diff.mean() <= MEAN_TOLERANCE and np.percentile(diff, 99) <= P99_TOLERANCE, (
        f"{hw}: mean {diff.mean():.2f}, p99 {np.percentile(diff, 99):.0f}")


@pytest.mark.parametrize("hw", [(200, 356), (360, 640)])
def test_a_model_input_above_half_the_frame_gets_the_full_decode(hw: tuple[int, int]) -> None:
    """No reduction is allowed there (half of 360 rows is below 200): the result is the full decode + resize,
    to the bit."""
    frame, full = _frame(_scene(2))
    assert np.array_equal(decode_image(frame, hw), _reference(full, hw))

