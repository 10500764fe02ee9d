"""The guard of aligner.refine_ecc: a refinement is accepted only if it does not lower the
agreement ECC optimises and stays with the matcher's inliers; otherwise the frame keeps its
feature homography (never dropped), with the reason. Synthetic images with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from difftex.artifacts import PRIOR_ONLY, Alignment
from difftex.capture import open_capture
from difftex.plugins.align.ecc import (
    EccConfig,
    EccRefiner,
    ecc_agreement,
    feature_error,
    guard_refinement,
    refine_frame,
)
from difftex.stage import StageContext

H_, W_ = 240, 320
YS, XS = np.mgrid[0:H_, 0:W_].astype(np.float32)
EVERYWHERE = np.ones((H_, W_), bool)


def glare(cx: float) -> np.ndarray:
    """A bright, soft-edged disc of radius 30 px centred at (cx, 120): a highlight."""
    d = np.hypot(XS - cx, YS - 120)
    return 0.35 / (1 + np.exp(np.clip((d - 30) / 1.5, -50, 50)))


def periodic_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A texture of period 4 px (invisible at the coarser pyramid levels, which average 2 x 2
    and 4 x 4 pixels) under a highlight that moved one period (4 px) between the views. The
    true homography is the identity; the coarse levels follow the highlight and the finest
    level then holds the texture one period off. Returns reference, frame and the feature
    inliers (a grid, exact under the identity)."""
    texture = 0.4 + 0.15 * np.sin(2 * np.pi * XS / 4) * np.sin(2 * np.pi * YS / 4)
    grid = np.column_stack([XS[10::40, 10::40].ravel(), YS[10::40, 10::40].ravel()])
    return (
        (texture + glare(160)).astype(np.float32),
        (texture + glare(164)).astype(np.float32),
        np.column_stack([grid, grid]).astype(np.float32),
    )


def test_periodic_texture_one_period_off_is_rejected():
    """Unguarded, ECC moves the identity 4 px (one period), and even raises its correlation
    (the highlight now matches too) and the tile-shift residual sees nothing: the texture looks
    the same one period off. The inliers say 4 px; guarded, the identity is kept."""
    reference, frame, points = periodic_pair()
    entry = {}
    reason, H = refine_frame(
        frame, reference, np.eye(3), EVERYWHERE, W_, H_, EccConfig(guard=False), entry, points
    )
    assert reason is None and abs(H[0, 2] + 4.0) < 0.2, H  # the wrong optimum
    assert entry["residual_px"] < 0.1  # the residual measure is fooled
    entry = {}
    reason, H = refine_frame(
        frame, reference, np.eye(3), EVERYWHERE, W_, H_, EccConfig(), entry, points
    )
    assert reason is None
    np.testing.assert_allclose(H, np.eye(3))
    assert entry["refine_status"] == "rejected: moves away from features"
    assert entry["refined"] is False
    assert entry["feature_error_px_unrefined"] < 1e-3
    assert abs(entry["feature_error_px_refined"] - 4.0) < 0.2
    assert entry["agreement_refined"] > entry["agreement_unrefined"]


@pytest.mark.parametrize("support", [None, PRIOR_ONLY])
def test_a_homography_only_the_prior_supports_is_dropped_when_ecc_cannot_refine_it(support):
    """A flat frame gives ECC nothing to converge on. A homography the features found keeps
    its place (the guard never drops such a frame); one only the orientation prior vouches
    for (matcher.guided's correlation candidate: on a repeated texture it can lock one
    period off) is dropped, with the reason; a refinement that converges keeps either."""
    reference = np.full((H_, W_), 0.4, np.float32)
    entry = {} if support is None else {"support": support}
    reason, H = refine_frame(
        reference.copy(), reference, np.eye(3), EVERYWHERE, W_, H_, EccConfig(), entry
    )
    if support is None:
        assert reason is None
        np.testing.assert_allclose(H, np.eye(3))
        assert entry["refine_status"].startswith("rejected: ECC refinement failed")
    else:
        assert H is None and "only the orientation prior" in entry["refine_status"]
        assert reason.startswith("ECC refinement failed") and "orientation prior" in reason
    textured, frame, _ = periodic_pair()
    entry = {} if support is None else {"support": support}
    reason, H = refine_frame(frame, textured, np.eye(3), EVERYWHERE, W_, H_, EccConfig(), entry)
    assert reason is None and H is not None and entry["refined"] is True


def test_a_shifted_homography_lowers_the_agreement():
    """On a random texture, a homography 1.5 px off correlates worse than the true one, by the
    measure ECC optimises; the guard refuses it without feature points."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.standard_normal((H_, W_)).astype(np.float32), (0, 0), 1.5)
    image = (0.4 + 0.1 * texture / texture.std()).astype(np.float32)
    off = np.array([[1, 0, 1.5], [0, 1, 0.0], [0, 0, 1.0]])
    right, wrong = ecc_agreement(image, image, [np.eye(3), off], EVERYWHERE)
    assert right > 0.999 and wrong < 0.9 * right
    entry = {}
    assert guard_refinement(image, image, np.eye(3), off, EVERYWHERE, None, 3.0, entry) == (
        "lowers agreement"
    )
    assert guard_refinement(image, image, off, np.eye(3), EVERYWHERE, None, 3.0, {}) is None


def test_feature_error_bound():
    """Inliers exact under H0; a refinement 0.8 px off stays within the 1 px allowance, one
    1.5 px off does not."""
    grid = np.column_stack([XS[::30, ::30].ravel(), YS[::30, ::30].ravel()])
    points = np.column_stack([grid, grid]).astype(np.float32)
    near = np.array([[1, 0, 0.8], [0, 1, 0.0], [0, 0, 1.0]])
    far = np.array([[1, 0, 1.5], [0, 1, 0.0], [0, 0, 1.0]])
    assert feature_error(np.eye(3), points) == pytest.approx(0.0, abs=1e-4)
    assert feature_error(far, points) == pytest.approx(1.5, abs=1e-4)
    rng = np.random.default_rng(0)
    image = (0.4 + 0.05 * rng.random((H_, W_))).astype(np.float32)
    entry = {}
    guard_refinement(image, image, np.eye(3), near, EVERYWHERE, points, 3.0, entry)
    assert entry["feature_error_px_refined"] == pytest.approx(0.8, abs=1e-3)
    why = guard_refinement(image, image, far, near, EVERYWHERE, points, 3.0, {})
    assert why in (None, "lowers agreement")  # closer to the features: not refused for them
    why = guard_refinement(image, image, near, far, EVERYWHERE, points, 3.0, {})
    assert why is not None


@pytest.fixture
def flat_capture(tmp_path):
    """Two views of a flat grey card (a slow shading, independent sensor noise): ECC has
    nothing to lock onto and does not converge."""
    rng = np.random.default_rng(1)
    base = 0.4 + 0.05 * cv2.GaussianBlur(
        rng.standard_normal((H_, W_)).astype(np.float32), (0, 0), 12
    )
    (tmp_path / "frames").mkdir()
    frames = []
    for k in range(2):
        image = base + 0.01 * rng.standard_normal((H_, W_))
        bgr = np.repeat(np.clip(image * 255 + 0.5, 0, 255).astype(np.uint8)[..., None], 3, 2)
        cv2.imwrite(str(tmp_path / f"frames/{k}.png"), bgr)
        frames.append({"image": f"frames/{k}.png"})
    (tmp_path / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": frames}, sort_keys=False)
    )
    return open_capture(tmp_path)


@pytest.mark.parametrize("guard", [True, False])
def test_flat_region_frame_is_kept_with_its_feature_homography(flat_capture, guard):
    """ECC on a flat region fails; guarded, the frame keeps its homography and says why
    (recorded in the run record too); unguarded it is dropped."""
    H0 = np.array([[1, 0, 0.3], [0, 1, -0.2], [0, 0, 1.0]])
    alignment = Alignment({0: np.eye(3), 1: H0})
    ctx = StageContext("refine", EccRefiner.defaults() | {"region": "all", "guard": guard})
    if not guard:
        with pytest.raises(Exception, match="dropped all 1"):
            EccRefiner().run(ctx, capture=flat_capture, alignment=alignment)
        return
    out = EccRefiner().run(ctx, capture=flat_capture, alignment=alignment)["alignment"]
    assert out.aligned == [0, 1]
    np.testing.assert_array_equal(out.homographies[1], H0)
    assert out.info[1]["refine_status"].startswith("rejected: ECC refinement failed")
    assert ctx.record["rejected"]["1"].startswith("rejected:")


def test_alignment_carries_inliers_through_its_state():
    """``Alignment.inliers`` survives the cache's state (float32, per frame, order kept for
    frame numbers past 9), and an alignment without them keeps its former state."""
    rng = np.random.default_rng(0)
    inliers = {k: rng.random((n, 4)).astype(np.float32) for k, n in ((2, 5), (10, 3), (11, 7))}
    homographies = {k: np.eye(3) for k in (0, 2, 10, 11)}
    meta, arrays = Alignment(homographies, inliers=inliers).to_state()
    back = Alignment.from_state(meta, arrays)
    assert sorted(back.inliers) == [2, 10, 11]
    for k, v in inliers.items():
        np.testing.assert_array_equal(back.inliers[k], v)
        assert back.inliers[k].dtype == np.float32
    meta, arrays = Alignment(homographies).to_state()
    assert set(arrays) == {"homographies"} and "inlier_counts" not in meta
    assert Alignment.from_state(meta, arrays).inliers == {}


@pytest.mark.parametrize("limit", [0.3, None])
def test_guided_drops_an_unconfirmed_homography_that_aligns_nothing(
    sim_capture, monkeypatch, limit
):
    """matcher.guided, when the prior doubts a features' homography and no candidate converges
    (forced here): one 40 px off aligns the images with agreement ~0.1 and is dropped (the
    refinement would now keep it, so the matcher must not); the true one is kept (null:
    both kept, the former behaviour)."""
    from difftex.plugins.align import guided

    capture = open_capture(sim_capture)
    true = {i: np.asarray(H, np.float64) for i, H in enumerate(capture.truth.homographies)}
    wrong = np.array([[1, 0, 40.0], [0, 1, 25.0], [0, 0, 1.0]]) @ true[2]
    alignment = Alignment({0: np.eye(3), 2: wrong, 3: true[3]})
    monkeypatch.setattr(guided, "best_candidate", lambda *args, **kwargs: None)
    config = guided.GuideConfig(max_disagreement=0.0, min_unconfirmed_agreement=limit)
    guide = guided._Guidance(
        capture, capture.load(0), capture.frames[0].orientation, alignment, config
    )
    assert guide.frame(2) == ("unconfirmed: dropped" if limit else "no candidate converged")
    assert guide.frame(3) == "no candidate converged"
    out = guide.alignment()
    if limit is None:
        assert out.aligned == [0, 2, 3]
        return
    assert out.aligned == [0, 3] and "orientation prior" in out.dropped[2]
    assert out.info[2]["unconfirmed_agreement"] < 0.25
    assert out.info[3]["unconfirmed_agreement"] > 0.6


@pytest.mark.parametrize("corner_shift_px", [3.0, 60.0])
def test_guided_refuses_a_prior_candidate_that_ecc_carried_away(
    sim_capture, monkeypatch, corner_shift_px
):
    """matcher.guided's correlation candidate is vouched for by the prior alone: refined (ECC
    forced here) to a homography that disagrees with the prior by more than max_disagreement
    of the diagonal it is refused and the frame stays unaligned; a few px from the prior it
    replaces the frame SIFT could not align (held-out glazed tiles: such a candidate, 100 px
    from the prior and 470 px from the truth, was kept)."""
    from difftex.plugins.align import guided

    capture = open_capture(sim_capture)
    w, h = capture.width, capture.height
    K = capture.intrinsics().matrix()
    H_pred = guided.frame_homography_prior(
        K, capture.frames[2].orientation, capture.frames[0].orientation
    )
    corners = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    moved = corners.copy()
    moved[2] += corner_shift_px  # a keystone: no similarity undoes it
    carried = cv2.getPerspectiveTransform(corners, moved) @ H_pred
    monkeypatch.setattr(guided, "register_by_correlation", lambda *a, **k: (H_pred, 0.5))
    monkeypatch.setattr(guided, "refine_ecc_pyramid", lambda *a, **k: (carried, 0.95))
    config = guided.GuideConfig()
    limit = config.max_disagreement * np.hypot(w, h)
    drift = guided.prediction_disagreement(carried, H_pred, w, h)
    guide = guided._Guidance(
        capture, capture.load(0), capture.frames[0].orientation, Alignment({0: np.eye(3)}), config
    )
    decision = guide.frame(2)
    out = guide.alignment()
    if corner_shift_px < 10:
        assert drift < limit
        assert decision == "prior" and out.aligned == [0, 2]
        np.testing.assert_allclose(out.homographies[2], carried)
        assert out.info[2]["support"] == PRIOR_ONLY  # the refinement must confirm it or drop it
        return
    assert drift > limit
    assert decision == "no candidate converged" and out.aligned == [0]
    assert "from the orientation prior" in out.info[2]["prior_candidate_refused"]
