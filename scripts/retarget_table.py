"""The README's "Network against the landmark baseline" rows from ``retarget_eval`` reports.

    python scripts/retarget_table.py runs/retarget_eval_network/report.json [more report.json]

Per avatar, one line for the still head (mean / p95 mm, the upper lip while the mouth is open,
the blink's eyelid error and, in brackets, the share of the blink carried) and one for the clip
with head motion (mean / p95, the peak move along the camera axis against the truth's and, with
``--head depth``, the truth's scaled by the skulls' size ratio as that path scales the head's
translation; the blink's share), for every method the report holds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

STILL = ("network", "network_head_network", "network_flow_only", "landmarks_clip", "oracle_clip", "rest")
POSE = ("network", "network_head_network", "landmarks_clip", "oracle_clip", "rest")


def rows(report: dict) -> list[str]:
    """The two text lines per avatar of one ``report.json``."""
    out = []
    for name, a in report["avatars"].items():
        cells = []
        for m in STILL:
            if x := a.get(m):
                e = x["eyelids_blink"]
                cells.append(f"{m}: {x['all']['mean_mm']:.2f}/{x['all']['p95_mm']:.2f} "
                             f"lip {x['upper_lip_open']['mean_mm']:.2f} blink {e['mean_mm']:.2f}({e['transfer']:.2f})")
        out.append(f"{name} STILL | " + " | ".join(cells))
        cells = []
        for m in POSE:
            if x := a.get("with_pose", {}).get(m):
                e, d = x["eyelids_blink"], x["peak_depth_motion_mm"]
                scaled = f" (x{x['head_size_ratio']:.3f}: {d['truth_size_scaled']:.1f})" if "truth_size_scaled" in d else ""
                cells.append(f"{m}: {x['all']['mean_mm']:.2f}/{x['all']['p95_mm']:.2f} "
                             f"depth {d['pred']:.1f}/{d['truth']:.1f}{scaled} blink({e['transfer']:.2f})")
        if cells:
            out.append(f"{name} POSE  | " + " | ".join(cells))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", type=Path)
    for path in ap.parse_args().reports:
        try:
            lines = rows(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError) as e:
            sys.exit(f"{path}: not a retarget_eval report ({e})")
        print("==", path)
        print("\n".join(lines))


if __name__ == "__main__":
    main()
