"""The network against the landmark baseline on people it has never seen (issue: transfer).

    python benchmarks/heldout_people.py --checkpoint CKPT --photos-json WORLD/photos.json \
        [--people 6] [--views crop wide rgb] [--set FIELD=VALUE] [--rt KEYWORD=VALUE] [--out runs/heldout]

For each held-out person of a photo world (``vfa synth --photos``; its ``photos.json`` names the
test split), that person's face performs a clip (neutral, jaw, smile, pucker, brows, blink,
talking; without and with head motion) that drives a remeshed avatar of the same face through
``vfa animate`` (:mod:`vfa.evaluation.heldout`). Prints the median explained motion (with head
pose, expression only, deforming vertices), per expression and per person; writes
``heldout.json`` and ``heldout.md`` into ``--out``. The landmark baseline and the exact flow do
not depend on the checkpoint and are cached under ``--out/baselines``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main(argv=None) -> int:
    from vfa.commands._args import key_value
    from vfa.evaluation.heldout import evaluate_heldout, table

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--photos-json", required=True, help="photos.json of a vfa synth --photos world")
    p.add_argument("--people", type=int, default=6, help="held-out people to score (default 6)")
    p.add_argument("--views", nargs="+", default=["crop"], choices=["crop", "wide", "rgb"])
    p.add_argument("--no-pose", action="store_true", help="expression-only clips alone")
    p.add_argument("--pose-only", action="store_true", help="clips with head motion alone")
    p.add_argument("--methods", nargs="+", default=["network", "landmarks", "oracle"],
                   choices=["network", "landmarks", "oracle"])
    p.add_argument("--crop-scale", type=float, default=None,
                   help="vfa animate --crop-scale for the wide and rgb views (default: the training framing)")
    p.add_argument("--flow", default="dense", choices=["dense", "generator"],
                   help="the network's flow: the distilled dense flow (paper, default) or the generator's own")
    p.add_argument("--head", default="depth", choices=["depth", "depth-landmarks", "network"],
                   help="the network's head motion (vfa animate --head; default depth)")
    p.add_argument("--rt", action="append", default=[], type=key_value, metavar="KEY=VALUE",
                   help="a MeshRetargeter keyword (JSON value) over the network's filters, e.g. "
                        "smooth_vertices=null (the network's rig only)")
    p.add_argument("--set", action="append", default=[], type=key_value, metavar="KEY=VALUE",
                   help="an AnimateOptions field (JSON value) for the network's runs, e.g. smooth_frames=1.0")
    p.add_argument("--out", default="runs/heldout")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    report = evaluate_heldout(a.checkpoint, a.photos_json, a.out, max_people=a.people, views=tuple(a.views),
                              poses=(False,) if a.no_pose else ((True,) if a.pose_only else (False, True)), methods=tuple(a.methods),
                              crop_scale=a.crop_scale, flow=a.flow, head=a.head,
                              network_options={**dict(a.set), **({"rig": dict(a.rt)} if a.rt else {})})
    md = table(report)
    print(md)
    from vfa.errors import atomic_path

    with atomic_path(Path(a.out, "heldout.md")) as tmp:
        tmp.write_text(md + "\n")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
