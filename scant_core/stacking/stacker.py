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
from .alignment import (affine3, align_scale, centre_scaling, estimate_transform, exposure_gain, full_rect,
                        largest_common_rect, rail_compose, scale_affine)
from .blend import blend
from .energy import energy_in_reference, energy_scale
from .index import clean_index
from .options import SliceRecord, StackingError, StackOptions, StackResult
from .prefilter import drop_blurred, sharpness_score, to_grey, to_unit
from .tuning import tuned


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

    def _prepare(self, src) -> dict:
        """The part of pass 1 that needs no neighbour: decode, grey, the alignment image, the
        sharpness score."""
        opt = self.options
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
        score = sharpness_score(to_unit(quarter))
        return {"shape": shape, "dtype": dtype, "scale": scale, "small": small, "detail": detail,
                "score": score, "grey": grey, "escale": energy_scale(shape, opt.energy_scale)}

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
        rail_sum: dict[int, float] = {}  # rail motion: the running sum of 1/s - 1 towards the reference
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
                    pending[order[pos]] = pool.submit(self._prepare, sources[order[pos]])

            for pos in range(workers):
                submit(pos)
            energies: list = []

            def fold(i, job, common):
                nonlocal best_e, best_i
                energy, inside = job.result()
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
                            w_small = estimate_transform(detail, details[p], levels=3 if prev is None else 1,
                                                         init=prev)
                            last_step[step] = w_small
                            T_step = affine3(scale_affine(w_small, scale))
                        else:
                            w_small, T_step = np.eye(2, 3), np.eye(3)
                        if opt.motion == "rail" and opt.align:
                            T, rail_sum[i] = rail_compose(to_ref[p], T_step, rail_sum[p], full)
                        else:
                            T = to_ref[p] @ T_step
                    g = gains[p] * exposure_gain(small, smalls[p], w_small) if opt.correct_exposure else 1.0
                to_ref[i], gains[i] = T, g
                # Keep only what a later neighbour can still need: the reference and the newest.
                smalls = {k: v for k, v in smalls.items() if k == ref}
                smalls[i] = small
                details = {k: v for k, v in details.items() if k == ref}
                details[i] = detail
                # The energy is measured in the pool; folded in here, in order (the same output
                # whatever the threads' timing), one slice behind.
                energies.append((i, pool.submit(energy_in_reference, p1.pop("grey"), T, g, e, opt.focus_sigma)))
                del p1
                while len(energies) > 1:
                    common = fold(*energies.pop(0), common)
                rec.kept = True  # provisionally; the pre-filter decides after all scores are in
            while energies:
                common = fold(*energies.pop(0), common)
        return {"records": recs, "to_ref": to_ref, "gains": gains, "best_e": best_e, "best_i": best_i,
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
        thr = drop_blurred(good, opt.sharpness_threshold) if opt.drop_blurred else None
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
        if opt.magnifications is not None and ref != opt.reference:
            bad = recs[opt.reference]
            raise StackingError(f"{bad.source}: the reference slice is unreadable ({bad.reason or 'no image'}); "
                                "the known magnifications are relative to it: delete it and resume the scan to retake it")
        to_ref = {k: m["to_ref"][k] for k in kept}
        gains = {k: m["gains"][k] for k in kept}
        for k in kept:
            recs[k].transform = np.round(to_ref[k][:2], 8).tolist()
            recs[k].gain = round(gains[k], 6)  # the offset stays 0: exposure changes are multiplicative
        idx_ref, idx_half = clean_index(m["best_i"], m["best_e"], kept, m["escale"], m["shape"])
        t2 = time.perf_counter()
        edof = blend(sources, kept, to_ref, gains, idx_ref, m["shape"], m["dtype"], idx_half, options=opt,
                     load=self._load)
        t3 = time.perf_counter()
        depth = idx_ref.astype(np.uint8 if max(kept) < 256 else np.uint16)
        return StackResult(edof, depth, recs, ref, full_rect(largest_common_rect(m["common"]), m["escale"]),
                           {"measure": t1 - t0, "index": t2 - t1, "blend": t3 - t2, "total": t3 - t0}, thr)


def focus_stack(sources: Sequence, options: StackOptions | None = None) -> StackResult:
    """Fuse a focus stack (paths or arrays, in Z order) into an EDOF image."""
    return FocusStacker(options).stack(sources)
