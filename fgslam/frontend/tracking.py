"""Pyramidal Lucas-Kanade tracking between consecutive frames with a forward-backward check."""

from __future__ import annotations

import cv2
import numpy as np


class KltTracker:
    """Track points from the previous image to the next one; a track survives if tracking it back lands within
    ``fb_max_px`` of where it started (forward-backward check) and it stays inside the image."""

    def __init__(self, window_px: int = 21, levels: int = 3, fb_max_px: float = 1.0,
                 backward_levels: int | None = None) -> None:
        self.window = (int(window_px), int(window_px))
        self.levels = int(levels)
        # the backward track starts where the forward one started: fewer levels search less around it
        self.backward_levels = self.levels if backward_levels is None else int(backward_levels)
        self.fb_max_px = float(fb_max_px)
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)

    def track(self, prev_img: np.ndarray, next_img: np.ndarray, uv_px: np.ndarray,
              guess_px: np.ndarray | None = None,
              H_prev_next: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Tracked positions (N, 2) and a mask of good tracks for points ``uv_px`` (N, 2) of the previous frame.

        ``guess_px`` (N, 2) is an optional initial guess for the new positions (e.g. from a predicted pose).
        ``H_prev_next`` (3, 3), a homography from the previous image to the next (e.g. the predicted rotation
        between them, ``K R K^-1``): the previous image is warped by it first, so that LK's translation-only
        model only has to take the rest (a yaw turn of 1.5 deg a frame otherwise left tracks 1-4 px off).
        """
        if H_prev_next is not None:
            h, w = next_img.shape[:2]
            # replicated borders: black ones would pull the coarse pyramid levels (1 in 4 tracks lost at 3 deg)
            prev_img = cv2.warpPerspective(prev_img, H_prev_next, (w, h), flags=cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_REPLICATE)
            uv_px = cv2.perspectiveTransform(np.asarray(uv_px, dtype=np.float32).reshape(-1, 1, 2),
                                             H_prev_next.astype(np.float64)).reshape(-1, 2)
        p0 = np.asarray(uv_px, dtype=np.float32).reshape(-1, 1, 2)
        n = len(p0)
        if n == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        flags = 0
        p1_init = None
        if guess_px is not None:
            p1_init = np.asarray(guess_px, dtype=np.float32).reshape(-1, 1, 2).copy()
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev_img, next_img, p0, p1_init, winSize=self.window,
                                              maxLevel=self.levels, criteria=self.criteria, flags=flags)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(next_img, prev_img, p1, p0.copy(), winSize=self.window,
                                               maxLevel=self.backward_levels, criteria=self.criteria,
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm((p0r - p0).reshape(-1, 2), axis=1)
        p1 = p1.reshape(-1, 2)
        h, w = next_img.shape[:2]
        inside = (p1[:, 0] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 1)
        good = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < self.fb_max_px) & inside
        return p1, good
