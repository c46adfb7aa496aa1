"""The stacker: pass 1 (each slice decoded, scored, aligned towards the reference and its focus
energy folded into the running arg-max, slices measured in pool threads while the alignment
runs in order), then the pre-filter, the index clean-up and the blend, in ``FocusStacker.stack``
and ``focus_stack``."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..project import ProjectError, read_image
from ..rawimage import is_raw
from .alignment import (affine3, align_scale, centre_scaling, choose_motion, estimate_transform, exposure_gain,
                        full_rect, largest_common_rect, rail_compose, refine_full_resolution, refinement_windows,
                        scale_affine, weigh_refinement)
from .blend import blend
from .energy import energy_in_reference, energy_scale
from .index import clean_index
from .options import SliceRecord, StackingError, StackOptions, StackResult
from .prefilter import auto_threshold, block_sharpness, drop_blurred, sharpest_somewhere, to_grey, to_unit
from .tuning import tuned


_WINDOW = 128  # px; the full-resolution refinement's windows,
_GRID = (6, 4)  # one in each cell of this grid
# From this width pass 1 decodes image files straight to grey (libtiff, libpng and libjpeg convert
# as they decode): at 20 MP a 121 ms colour decode and a 23 ms conversion become a 69 ms decode.
# Not below: the decoders round the grey differently (by one level in some pixels), which would
# move the scanner's 2 MP stacks off their outputs.
GREY_DECODE_WIDTH = 3000


class FocusStacker:
    def __init__(self, options: StackOptions | None = None):
        self.options = options or StackOptions()

    # ------------------------------------------------------------------ inputs

    @staticmethod
    def _name(src) -> str:
        return str(src) if not isinstance(src, np.ndarray) else "<array>"

    @staticmethod
    def _load(src) -> tuple[np.ndarray, bool]:
        """The image, and whether its channels are in OpenCV's BGR order: files are read as
        stored (swapping them costs 35 ms a 20 MP slice, in each pass), arrays are RGB."""
        if isinstance(src, np.ndarray):
            return src, False
        return read_image(Path(src), bgr=True), True

    # ------------------------------------------------------------------ pass 1

    @staticmethod
    def _load_grey(src) -> np.ndarray | None:
        """An image file decoded straight to grey in its own depth; None for arrays and RAW files."""
        if isinstance(src, np.ndarray) or is_raw(src):
            return None
        grey = cv2.imread(str(src), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
        if grey is None:  # the colour reader's one-line error (missing, truncated, corrupt), or its image
            return to_grey(read_image(Path(src), bgr=True), True)
        return grey

    def _prepare(self, src, channels: tuple | None = None) -> dict:
        """The part of pass 1 that needs no neighbour: decode, grey, the alignment image, the
        sharpness score. ``channels``: the stack's (``shape[2:]``) once a first slice showed it
        is at least GREY_DECODE_WIDTH wide; files are then decoded to grey only (their channels
        are checked when pass 2 decodes them in colour)."""
        opt = self.options
        grey = self._load_grey(src) if channels is not None else None
        if grey is not None:
            shape, dtype = grey.shape + channels, grey.dtype
        else:
            img, bgr = self._load(src)
            shape, dtype = img.shape, img.dtype
            grey = to_grey(img, bgr)
            del img
        scale = align_scale(grey.shape[1], opt.align_width)
        quarter = cv2.resize(grey, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
        small = to_unit(grey if scale == 1.0 else quarter if scale == 0.25 else
                        cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
        detail = small - cv2.GaussianBlur(small, (0, 0), opt.align_highpass_sigma) \
            if opt.align_highpass_sigma > 0 and opt.align and opt.magnifications is None else small
        blocks = block_sharpness(to_unit(quarter))
        score = (float(np.percentile(blocks, 99.5)), float(np.percentile(blocks, 10)))  # sharpness_score
        return {"shape": shape, "dtype": dtype, "scale": scale, "small": small, "detail": detail,
                "score": score, "grey": grey, "escale": energy_scale(shape, opt.energy_scale), "blocks": blocks}

    def _measure(self, sources: list) -> dict:
        """Pass 1, from the reference slice outwards: scores, transforms, gains, the focus argmax.

        Working outwards, each slice's neighbour towards the reference is
        already done, so every transform and every energy map lands directly in
        the reference frame, and the alignment's template is always the slice
        farther out, whose own in-focus detail then drives its transform. Only
        the alignment is sequential: the next slices are decoded and measured
        meanwhile. The focus energy is measured on the slice resampled into the
        reference frame (from 3000 px wide, at half scale, in the slice's own
        frame, and the energy map resampled).
        """
        opt = self.options
        n = len(sources)
        recs = [SliceRecord(i, self._name(src)) for i, src in enumerate(sources)]
        want = opt.reference if opt.reference is not None else n // 2
        order = [want] + list(range(want + 1, n)) + list(range(want - 1, -1, -1))
        to_ref: dict[int, np.ndarray] = {}
        gains: dict[int, float] = {}  # exposure gain into the reference's exposure
        smalls: dict[int, np.ndarray] = {}
        details: dict[int, np.ndarray] = {}  # the high-passed smalls the alignment works on
        greys: dict[int, np.ndarray] = {}  # full-resolution greys, for the refinement
        blocks_ref: dict[int, np.ndarray] = {}  # each slice's block sharpness, in the reference frame
        rail_sum: dict[int, float] = {}  # rail motion: the running sum of 1/s - 1 towards the reference
        # motion "auto": the same steps chained as products too; pass 1 runs on the rail chain and
        # the choice (choose_motion, once every step is in) picks the transforms the blend uses.
        lens_to_ref: dict[int, np.ndarray] = {}
        shape = dtype = scale = None
        ref = None
        best_e = best_i = common = None
        last_step: dict[int, np.ndarray] = {}  # the latest alignment step on each side of the reference
        e = 1.0
        workers = max(1, opt.workers)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            pending = {}

            def submit(pos):
                if pos < len(order):
                    wide = shape is not None and shape[1] >= GREY_DECODE_WIDTH
                    pending[order[pos]] = pool.submit(self._prepare, sources[order[pos]],
                                                      tuple(shape[2:]) if wide else None)

            for pos in range(workers):
                submit(pos)
            energies: list = []
            quiet: list[float] = []  # each slice's quietest energy (energy_in_reference)

            def fold(i, job, common):
                nonlocal best_e, best_i
                energy, inside, q = job.result()
                quiet.append(q)
                if inside is not None:
                    common = inside if common is None else (common & inside)
                if best_e is None:
                    best_e = energy
                    best_i = np.full(energy.shape, i, np.uint8 if n <= 256 else np.uint16)
                else:
                    # In place with OpenCV (threaded, no temporaries): at 20 MP NumPy's where() was
                    # most of the per-slice bookkeeping.
                    better = cv2.compare(energy, best_e, cv2.CMP_GT)
                    cv2.max(energy, best_e, dst=best_e)
                    np.putmask(best_i, better, i)
                return common

            for pos, i in enumerate(order):
                rec = recs[i]
                job = pending.pop(i)
                submit(pos + workers)  # bounded look-ahead: memory stays that of a few slices
                try:
                    p1 = job.result()
                except ProjectError as exc:
                    rec.reason = str(exc)
                    continue
                if shape is None:
                    shape, dtype, scale, e = p1["shape"], p1["dtype"], p1["scale"], p1["escale"]
                    full = shape[:2]
                elif p1["shape"] != shape or p1["dtype"] != dtype:
                    s2 = p1["shape"]
                    rec.reason = (f"{rec.source}: {s2[1]}x{s2[0]} {p1['dtype']} differs from the stack's "
                                  f"{shape[1]}x{shape[0]} {dtype}; skipped")
                    continue
                small, detail = p1["small"], p1["detail"]
                rec.score, rec.noise_floor = p1["score"]
                # The neighbour towards the reference that was read successfully.
                step = -1 if i > want else 1
                p = next((j for j in range(i + step, want + step, step) if j in to_ref), None) \
                    if ref is not None else None
                if ref is None:  # the first readable slice defines the frame
                    ref = i
                    T, g = np.eye(3), 1.0
                    rail_sum[i] = 0.0
                    if opt.magnifications is not None:
                        T = centre_scaling(opt.magnifications[i], full)
                else:
                    if p is None:
                        p = ref
                    if opt.magnifications is not None:
                        T = centre_scaling(opt.magnifications[i], full)
                        T_step = np.linalg.inv(to_ref[p]) @ T
                        w_small = scale_affine(T_step[:2], 1.0 / scale) if scale != 1.0 else T_step[:2]
                    else:
                        if opt.align:
                            # Steps along a rail are alike: the previous one on this side starts
                            # the next, which then needs no coarse search.
                            prev = last_step.get(step)
                            refine = opt.align_refine and scale <= 0.5
                            unc_coarse: dict = {}
                            w_small = estimate_transform(detail, details[p], levels=3 if prev is None else 1,
                                                         init=prev, model=opt.align_model,
                                                         uncertainty=unc_coarse if refine else None)
                            T_step = affine3(scale_affine(w_small, scale))
                            if refine:
                                # The high-pass at 3 full-resolution px: the finest detail, what
                                # is in focus (3 or 6 px: 0.12 or 0.11 px at the corners on the
                                # 24-slice test stack; the reduced images alone: 1.2 px).
                                sigma = opt.align_highpass_sigma
                                win = refinement_windows(detail, scale, full, grid=_GRID, window=_WINDOW)
                                unc_fine: dict = {}
                                T_fine = affine3(refine_full_resolution(p1["grey"], greys[p], T_step[:2], win,
                                                                        _WINDOW, sigma, opt.align_model,
                                                                        uncertainty=unc_fine))
                                sd_c = unc_coarse.get("corner_sd")
                                T_step = weigh_refinement(T_step, None if sd_c is None else sd_c / scale, T_fine,
                                                          unc_fine.get("corner_sd"), scale)
                                w_small = scale_affine(T_step[:2], 1.0 / scale)
                            last_step[step] = w_small
                        else:
                            w_small, T_step = np.eye(2, 3), np.eye(3)
                        if opt.motion in ("rail", "auto") and opt.align:
                            T, rail_sum[i] = rail_compose(to_ref[p], T_step, rail_sum[p], full)
                        else:
                            T = to_ref[p] @ T_step
                        if opt.motion == "auto":
                            lens_to_ref[i] = lens_to_ref[p] @ T_step
                    g = gains[p] * exposure_gain(small, smalls[p], w_small) if opt.correct_exposure else 1.0
                to_ref[i], gains[i] = T, g
                lens_to_ref.setdefault(i, T)  # the reference, and the geometry path: one chain
                # The block sharpness in the reference frame (a block is 8 px at quarter scale).
                bl = p1["blocks"]
                S = np.array([[1 / 32, 0, 1 / 64 - 0.5], [0, 1 / 32, 1 / 64 - 0.5], [0, 0, 1]])
                blocks_ref[i] = bl if np.allclose(T, np.eye(3)) else cv2.warpAffine(
                    bl, (S @ T @ np.linalg.inv(S))[:2].astype(np.float32), (bl.shape[1], bl.shape[0]),
                    flags=cv2.INTER_LINEAR, borderValue=-1.0)
                # Keep only what a later neighbour can still need: the reference and the newest.
                smalls = {k: v for k, v in smalls.items() if k == ref}
                smalls[i] = small
                details = {k: v for k, v in details.items() if k == ref}
                details[i] = detail
                greys = {k: v for k, v in greys.items() if k == ref}
                greys[i] = p1["grey"]
                # The energy is measured in the pool; folded in here, in order (the same output
                # whatever the threads' timing), one slice behind.
                energies.append((i, pool.submit(energy_in_reference, p1.pop("grey"), T, g, e, opt.focus_sigma)))
                del p1
                while len(energies) > 1:
                    common = fold(*energies.pop(0), common)
                rec.kept = True  # provisionally; the pre-filter decides after all scores are in
            while energies:
                common = fold(*energies.pop(0), common)
        return {"records": recs, "to_ref": to_ref, "lens_to_ref": lens_to_ref, "gains": gains, "best_e": best_e,
                "best_i": best_i,
                "quiet": float(np.median(quiet)) if quiet else None, "blocks": blocks_ref,
                "shape": shape, "dtype": dtype, "reference": ref, "escale": e,
                "common": common if common is not None or best_e is None else np.ones(best_e.shape, bool)}

    # ------------------------------------------------------------------ entry

    def stack(self, sources: Sequence) -> StackResult:
        sources = list(sources)
        if not sources:
            raise StackingError("empty stack: give at least one image")
        with tuned():  # one OpenBLAS thread, freed pages reused: see tuning.py
            return self._stack(sources)

    def _stack(self, sources: list) -> StackResult:
        opt = self.options
        t0 = time.perf_counter()
        m = self._measure(sources)
        t1 = time.perf_counter()
        recs: list[SliceRecord] = m["records"]
        good = [r for r in recs if r.score is not None]
        if not good:
            raise StackingError("no readable image in the stack: " + "; ".join(r.reason or r.source for r in recs))
        # Slices clearly sharpest somewhere are kept whatever their score, where that is at
        # least a twentieth of the threshold (0.75 % of the stack's best: the ends of a 20 MP x
        # 30 stack win blocks at 3 %; a slice focused 30 mm off the specimen still wins a few
        # blocks of background, at 0.2 %).
        protect = sharpest_somewhere(m["blocks"], {r.index: r.noise_floor for r in good},
                                     least=0.05 * auto_threshold([r.score for r in good])) \
            if opt.sharpness_threshold is None else set()
        thr = drop_blurred(good, opt.sharpness_threshold, protect) if opt.drop_blurred else None
        kept = [r.index for r in good if r.kept]
        if len(kept) < 2:
            best = max(good, key=lambda r: r.score)
            img, bgr = self._load(sources[best.index])
            if bgr and img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
            for r in good:
                r.kept = r is best
            best.reason = "passed through: fewer than two usable slices"
            best.transform = np.eye(3)[:2].tolist()
            depth = np.full(img.shape[:2], best.index, np.uint8 if best.index < 256 else np.uint16)
            return StackResult(img, depth, recs, best.index, (0, 0, img.shape[1], img.shape[0]),
                               {"measure": t1 - t0, "total": time.perf_counter() - t0}, thr, True)
        ref = m["reference"]
        motion = self._motion(m, kept)
        if opt.magnifications is not None and ref != opt.reference:
            bad = recs[opt.reference]
            raise StackingError(f"{bad.source}: the reference slice is unreadable ({bad.reason or 'no image'}); "
                                "the known magnifications are relative to it: delete it and resume the scan to retake it")
        to_ref = {k: m["to_ref"][k] for k in kept}
        gains = {k: m["gains"][k] for k in kept}
        for k in kept:
            recs[k].gain = round(gains[k], 6)  # the offset stays 0: exposure changes are multiplicative
        # Only the slices in the output: a dropped slice's transform was estimated as a link of the
        # chain and to place its focus votes, from next to nothing in focus, and nothing checks it
        # (the end slice of the 20 MP x 30 independent stack: 0.35 px at the corners, the kept
        # ones 0.18), so it is not reported as an alignment.
        for k, T in m["to_ref"].items():
            if recs[k].kept:
                recs[k].transform = np.round(T[:2], 8).tolist()
            else:
                why = "; not in the output, whose frame is its own" if k == ref else \
                    "; transform not reported (a link of the chain only)"
                recs[k].reason = (recs[k].reason or "dropped") + why
        idx_ref, idx_half, detail = clean_index(m["best_i"], m["best_e"], kept, m["escale"], m["shape"],
                                                quiet=m["quiet"])
        t2 = time.perf_counter()
        edof = blend(sources, kept, to_ref, gains, idx_ref, m["shape"], m["dtype"], idx_half, options=opt,
                     load=self._load, detail=detail if opt.flat_denoise else None)
        t3 = time.perf_counter()
        depth = idx_ref.astype(np.uint8 if max(kept) < 256 else np.uint16)
        return StackResult(edof, depth, recs, ref, full_rect(largest_common_rect(m["common"]), m["escale"]),
                           {"measure": t1 - t0, "index": t2 - t1, "blend": t3 - t2, "total": t3 - t0}, thr,
                           motion=motion)

    def _motion(self, m: dict, kept: list[int]) -> dict:
        """The composition the transforms use, and with motion "auto" the choice and why; with
        "lens" chosen, ``m["to_ref"]`` becomes the product chain (the energy maps of pass 1 were
        placed with the rail chain, which lies within ``chains_apart_px`` of it). Judged on the kept
        slices: the dropped ones, with next to nothing in focus, have the least certain steps."""
        opt = self.options
        if opt.magnifications is not None or not opt.align:
            return {"model": "geometry" if opt.align else "none", "chosen_by": "option"}
        if opt.motion != "auto":
            return {"model": opt.motion, "chosen_by": "option"}
        ref = m["reference"]
        on = [k for k in kept if k in m["to_ref"]] + ([] if ref in kept else [ref])
        model, why = choose_motion({k: m["to_ref"][k] for k in on}, {k: m["lens_to_ref"][k] for k in on}, ref,
                                   m["shape"])
        if model == "lens":
            m["to_ref"] = m["lens_to_ref"]
        return {"model": model, "chosen_by": "auto", **why}


def focus_stack(sources: Sequence, options: StackOptions | None = None) -> StackResult:
    """Fuse a focus stack (paths or arrays, in Z order) into an EDOF image."""
    return FocusStacker(options).stack(sources)
