"""Batched descriptor matching (lapnav.localization.matching) against OpenCV's brute-force matcher, frame by
frame with the ratio test, on descriptors where the true matches are known."""

from __future__ import annotations

import cv2
import numpy as np

from lapnav.localization.matching import match_frames, top2_per_segment


def _reference(query, train, offsets, ratio, norm):
    bf = cv2.BFMatcher(norm)
    out = set()
    for a, b in zip(offsets[:-1], offsets[1:]):
        if b - a < 2:
            continue
        q = query if norm == cv2.NORM_HAMMING else np.float32(query)
        t = train[a:b] if norm == cv2.NORM_HAMMING else np.float32(train[a:b])
        for m in bf.knnMatch(q, t, k=2):
            if m[0].distance < ratio * m[1].distance:
                out.add((m[0].queryIdx, a + m[0].trainIdx))
    return out


def _data(rng, binary):
    width = 32 if binary else 128
    train = rng.integers(0, 256 if binary else 120, (700, width)).astype(np.uint8)
    query = rng.integers(0, 256 if binary else 120, (300, width)).astype(np.uint8)
    truth = rng.choice(700, 150, replace=False)  # half of the queries are noisy copies of map rows
    noise = rng.integers(-4, 5, (150, width)) if not binary else 0
    query[:150] = np.clip(train[truth].astype(int) + noise, 0, 255) if not binary else train[truth]
    if binary:  # flip a few bits
        flips = rng.integers(0, 8, (150, width))
        query[:150] ^= (rng.random((150, width)) < 0.05).astype(np.uint8) << flips.astype(np.uint8)
    return query, train, truth


def test_float_matches_equal_bruteforce_per_frame():
    rng = np.random.default_rng(3)
    query, train, truth = _data(rng, False)
    offsets = np.array([0, 250, 251, 251, 500, 700])  # includes a 1-row and an empty frame
    qi, ti, dist = match_frames(query, train, offsets, 0.8, binary=False)
    assert set(zip(qi.tolist(), ti.tolist())) == _reference(query, train, offsets, 0.8, cv2.NORM_L2)
    np.testing.assert_allclose(
        dist, np.linalg.norm(np.float32(query[qi]) - np.float32(train[ti]), axis=1), rtol=1e-4, atol=1e-2
    )
    found = dict(zip(qi.tolist(), ti.tolist()))
    assert sum(found.get(i) == truth[i] for i in range(150)) >= 145  # the true matches are found
    assert all(q < 150 for q in qi)  # random queries fail the ratio test


def test_binary_matches_equal_bruteforce_per_frame():
    rng = np.random.default_rng(4)
    query, train, _ = _data(rng, True)
    offsets = np.array([0, 300, 700])
    qi, ti, _ = match_frames(query, train, offsets, 0.8, binary=True)
    assert set(zip(qi.tolist(), ti.tolist())) == _reference(query, train, offsets, 0.8, cv2.NORM_HAMMING)


def test_top2_per_segment():
    d = np.array([[5.0, 1.0, 3.0, 7.0, 2.0], [0.5, 9.0, 8.0, 1.0, 1.5]], np.float32)
    i, b, s = top2_per_segment(d, np.array([0, 3, 3, 5]))
    assert i.tolist() == [[1, -1, 4], [0, -1, 3]]
    assert b.tolist() == [[1.0, np.inf, 2.0], [0.5, np.inf, 1.0]]
    assert s.tolist() == [[3.0, np.inf, 7.0], [8.0, np.inf, 1.5]]
