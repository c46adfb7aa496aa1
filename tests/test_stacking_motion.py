"""``motion="auto"`` (the default): the composition of neighbour steps chosen per stack, on a
focus-ring-like stack made outside the synthetic scanner (benchmarks/independent_stack.py: a 2-D
magnification linear in the slice index) and on the scanner's own rail stack."""

import json
import sys
from pathlib import Path

import numpy as np

from scant_core.stacking import StackOptions, focus_stack
from scant_core.synthetic import SyntheticCamera

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))

from independent_stack import corner_error, make_stack  # noqa: E402
from test_stacking import _stack_config  # noqa: E402


def _psnr(a, b, inset=40):
    sl = (slice(inset, -inset), slice(inset, -inset))
    return 10 * np.log10(255.0 ** 2 / np.mean((a[sl].astype(float) - b[sl].astype(float)) ** 2))


def test_auto_picks_lens_on_a_focus_ring_stack_and_fuses_like_lens():
    """12 slices at 960 x 640, 10 % magnification: the two chains are 2 px apart at the corners."""
    st = make_stack(960, 640, 12, seed=1, magnification=0.10, levels=10)
    res = {m: focus_stack(st.slices, StackOptions(reference=0, motion=m)) for m in ("auto", "lens", "rail")}
    auto = res["auto"]
    assert auto.motion["model"] == "lens" and auto.motion["chosen_by"] == "auto", auto.motion
    assert "straighter" in auto.motion["reason"] and auto.motion["clear"], auto.motion
    # The transforms are the explicit lens chain's, and within a fraction of a pixel of the truth.
    assert [s.transform for s in auto.slices] == [s.transform for s in res["lens"].slices]
    assert max(corner_error(s.transform, t, 960, 640) for s, t in zip(auto.slices, st.transforms)
               if s.kept) < 0.4
    # The EDOF: pass 1's energy maps were placed with the rail chain, so not bit-identical to
    # lens, but as close to the truth, and far above rail's.
    p = {m: _psnr(r.edof, st.truth) for m, r in res.items()}
    assert p["auto"] > p["lens"] - 0.3 and p["auto"] > p["rail"] + 3.0, p
    assert _psnr(auto.edof, res["lens"].edof) > 45.0
    # The choice and why travel with the per-slice record, as JSON.
    rec = json.loads(json.dumps(auto.record()))
    assert rec["motion"]["model"] == "lens" and rec["motion"]["bend_px"]["rail"] != 0


def test_auto_picks_rail_on_the_scanners_rail_stack_and_fuses_exactly_like_rail():
    cfg = _stack_config()
    cam = SyntheticCamera(cfg)
    rng = np.random.default_rng(5)
    slices = [cam.capture(20.0, 60.0, z, rng).image for z in cfg.slices()]
    auto, rail = focus_stack(slices), focus_stack(slices, StackOptions(motion="rail"))
    assert auto.motion["model"] == "rail" and auto.motion["chains_apart_px"] > 1.0, auto.motion
    assert np.array_equal(auto.edof, rail.edof) and np.array_equal(auto.depth, rail.depth)
    assert [s.transform for s in auto.slices] == [s.transform for s in rail.slices]
    assert focus_stack(slices, StackOptions(motion="lens")).motion == {"model": "lens", "chosen_by": "option"}


def test_auto_keeps_rail_where_the_chains_agree():
    """A 2 % magnification over 6 small slices: the models differ by hundredths of a pixel."""
    from test_output_digests import _small_stack

    res = focus_stack(_small_stack(), StackOptions())
    assert res.motion["model"] == "rail" and res.motion["chains_apart_px"] < 0.3
    assert "either fits" in res.motion["reason"]
