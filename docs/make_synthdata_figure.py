"""Make the contact sheet in docs/synthetic-data.md with ``scant synth-data`` itself.

    .venv/bin/scant demo --out demo_project          # a reconstructed synthetic scan (with its rig)
    .venv/bin/python docs/make_synthdata_figure.py demo_project

Renders eight 512 x 512 samples (Cycles, 16 samples) of the demo's reconstructed, textured model
rigged from its ground truth, and copies the run's contact sheet (boxes from the masks, the skeleton,
keypoints filled where seen and ringed where hidden) to docs/img/synth_contact_sheet.jpg.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scant_core.synthdata.generate import SynthOptions, generate  # noqa: E402


def main(project: str) -> int:
    out = Path(tempfile.mkdtemp(prefix="scant-synth-fig-"))
    result = generate([Path(project)], SynthOptions(n=8, out=out, width=512, height=512, seed=3, samples=16,
                                                    formats=("coco",), sheet=8))
    if result.failed:
        print(result.failed)
        return 1
    dst = ROOT / "docs" / "img" / "synth_contact_sheet.jpg"
    shutil.copyfile(out / "report" / "contact_sheet.jpg", dst)
    print(f"{dst} ({result.bytes_per_sample / 1e3:.0f} KB a sample, {result.seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
