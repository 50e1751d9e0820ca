"""Handwriting generator: seeding, shapes, labels, styles of "D", canvas and legibility."""

from __future__ import annotations

import math

import pytest
import torch

from torch_eioc.sim.handwriting import (
    LETTERS,
    Canvas,
    HandwritingConfig,
    LegibilityCheck,
    letter_demonstrations,
    letter_template,
    style_templates,
)
from torch_eioc.sim.metrics import dtw_distance

F64 = torch.float64


def _small(letter: str = "D", **kw) -> HandwritingConfig:
    return HandwritingConfig(letter=letter, n_writers=6, horizon=40, **kw)


def test_default_is_the_papers_data_set():
    cfg = HandwritingConfig()
    assert (cfg.letter, cfg.n_writers, cfg.demos_per_writer, cfg.n_demos) == ("D", 60, 2, 120)
    demos = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(0))
    assert demos.paths.shape == (120, 101, 2) and demos.paths.dtype == F64
    assert demos.style.shape == (120,) and demos.style.dtype == torch.long
    assert torch.bincount(demos.style).tolist() == [60, 60]  # balanced over the writers
    assert demos.writer.tolist() == [w for w in range(60) for _ in range(2)]
    # both demonstrations of a writer share the writer's style
    assert torch.equal(demos.style[0::2], demos.style[1::2])
    assert demos.style_names == LETTERS["D"] and demos.fps == 20


@pytest.mark.parametrize("letter", sorted(LETTERS))
def test_seeded_and_documented_shapes(letter):
    cfg = _small(letter)
    a = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(3))
    b = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(3))
    c = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(4))
    for x, y in zip(a[:3], b[:3], strict=True):
        assert torch.equal(x, y)
    assert not torch.equal(a.paths, c.paths)
    assert a.paths.shape == (12, 41, 2) and torch.isfinite(a.paths).all()
    f32 = letter_demonstrations(
        cfg, generator=torch.Generator().manual_seed(3), dtype=torch.float32
    )
    assert f32.paths.dtype == torch.float32
    torch.testing.assert_close(f32.paths.double(), a.paths, atol=1e-7, rtol=0)
    # a letter of about the configured height around the canvas origin
    span = a.paths[..., 1].amax(1) - a.paths[..., 1].amin(1)
    assert float(span.min()) > 0.07 and float(span.max()) < 0.14
    assert float(a.paths.mean((0, 1)).abs().max()) < 0.02


def test_variability_switches_off():
    cfg = _small(
        scale_std=0, shear_std=0, rotation_std=0, offset_std=0, time_warp_std=0, tremor_std=0
    )
    demos = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(0))
    # every demonstration then follows its style's template exactly (same points, re-timed)
    dense = style_templates("D", 2001)
    for path, s in zip(demos.paths, demos.style, strict=True):
        nearest = torch.cdist(path, dense[s]).min(-1).values
        assert float(nearest.max()) < 1e-4
    # the time warp then is the same for everyone: identical paths within a style
    for s in (0, 1):
        group = demos.paths[demos.style == s]
        torch.testing.assert_close(group, group[:1].expand_as(group))


def test_styles_of_d_visit_the_same_points_in_different_order():
    a = letter_template("D", "stem-first", 400)
    b = letter_template("D", "bowl-first", 400)
    # the same set of points: Hausdorff distance ~ 0 (b is a reversed)
    hausdorff = max(
        float(torch.cdist(a, b).min(1).values.max()), float(torch.cdist(b, a).min(1).values.max())
    )
    assert hausdorff < 1e-3 * 0.1
    torch.testing.assert_close(b, a.flip(0), atol=1e-12, rtol=0)
    # the same start and end point (top of the stem)...
    torch.testing.assert_close(a[0], b[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(a[-1], a[0], atol=1e-12, rtol=0)
    # ...but a different first motion: down the stem vs right along the bowl
    da, db = a[5] - a[0], b[5] - b[0]
    assert da[1] < 0 and abs(float(da[0])) < 1e-12
    assert db[0] > 0
    # and far apart in DTW (order matters)
    assert float(dtw_distance(a, b)) > 0.02
    # the stem x is the leftmost point, the letter is 0.1 m high
    assert float(a[:, 1].max() - a[:, 1].min()) == pytest.approx(0.1, rel=1e-4)


def test_templates_are_arc_length_uniform():
    for letter, styles in LETTERS.items():
        for style in styles:
            p = letter_template(letter, style, 300)
            steps = (p[1:] - p[:-1]).norm(dim=-1)
            # equal steps, except where a step cuts a corner (the stem meets the bowl)
            uniform = (steps / steps.median() - 1).abs() < 0.01
            assert int((~uniform).sum()) <= 2, (letter, style)
    assert style_templates("O").shape == (2, 200, 2)


def test_legibility_check_classifies_demonstrations():
    gen = torch.Generator().manual_seed(1)
    train = letter_demonstrations(_small(), generator=gen)
    held_out = letter_demonstrations(_small(), generator=gen)
    check = LegibilityCheck.calibrate(style_templates("D"), held_out.paths, held_out.style)
    verdict = check.classify(train.paths)
    assert verdict.distance.shape == (12, 2)
    assert torch.equal(verdict.style, train.style)
    assert bool(verdict.legible.all())
    # a scribble (the mean of both styles, Fig. 3a) and an unfinished letter are not legible
    mean = style_templates("D").mean(0)
    half = letter_template("D", "stem-first")[:80]
    assert not check.classify(mean).legible
    assert not check.classify(half).legible
    # the threshold is margin x the largest held-out distance
    own = dtw_distance(held_out.paths, style_templates("D")[held_out.style])
    assert check.threshold == pytest.approx(1.5 * float(own.max()))


def test_canvas_round_trip_and_geometry():
    canvas = Canvas()
    origin, rot = canvas.frame()
    torch.testing.assert_close(rot.T @ rot, torch.eye(3, dtype=F64))
    assert float(torch.linalg.det(rot)) == pytest.approx(1.0)
    uv = torch.randn(4, 5, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    xyz = canvas.to_world(uv, 0.01)
    back = canvas.to_canvas(xyz)
    torch.testing.assert_close(back[..., :2], uv)
    torch.testing.assert_close(back[..., 2], torch.full((4, 5), 0.01, dtype=F64))
    # v is up, u to the robot's right
    torch.testing.assert_close(
        canvas.to_world(torch.tensor([0.0, 0.1], dtype=F64)) - origin,
        torch.tensor([0.0, 0.0, 0.1], dtype=F64),
    )
    torch.testing.assert_close(
        canvas.to_world(torch.tensor([0.1, 0.0], dtype=F64)) - origin,
        torch.tensor([0.0, -0.1, 0.0], dtype=F64),
    )


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="letter"):
        HandwritingConfig(letter="Q")
    with pytest.raises(ValueError, match="n_writers"):
        HandwritingConfig(n_writers=1)
    with pytest.raises(ValueError, match="tremor_std"):
        HandwritingConfig(tremor_std=-1.0)
    with pytest.raises(ValueError, match="fps"):
        HandwritingConfig(fps=0)
    with pytest.raises(ValueError, match="style"):
        letter_template("D", "clockwise")
    with pytest.raises(ValueError, match="orthonormal"):
        Canvas(v_axis=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="threshold"):
        LegibilityCheck(style_templates("D"), math.nan)
    with pytest.raises(ValueError, match="paths"):
        LegibilityCheck(style_templates("D"), 0.01).classify(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="xyz"):
        Canvas().to_canvas(torch.zeros(2))
