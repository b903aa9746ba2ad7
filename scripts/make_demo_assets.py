"""Rebuild the demo's bundled data in ``src/vfa/assets/demo/`` from the synthetic world.

    python scripts/make_demo_assets.py [--frames 60] [--seed 0]

- ``avatar.obj`` (+ ``.mtl``, ``.png``): a remeshed face (its own topology, no vertex is a
  landmark) with the astronaut photo's texture; not one of the training identities, but near
  their distribution (they are seeded variations of the same two photos).
- ``stylised.obj`` (+ ``.mtl``, ``.png``): the stylised non-human head (exaggerated proportions,
  non-skin texture): ``vfa demo --stylised``. Out of the default checkpoint's distribution.
- ``driving/``: one RGBD clip in the dataset layout of a *held-out* (test split) identity of
  world seed ``--seed``, the seed the default checkpoint was trained with, so the performer is
  not a training identity either.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "src/vfa/assets/demo"))
    args = ap.parse_args()

    from vfa.synthetic.avatars import make_avatar
    from vfa.synthetic.clips import synthesize
    from vfa.export.obj import write_obj

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for kind, name in (("remeshed", "avatar.obj"), ("stylised", "stylised.obj")):
        head = make_avatar(kind, seed=args.seed).head
        write_obj(out / name, head.vertices(), head.faces, head.corner_uv, head.texture)
    driving = out / "driving"
    if driving.exists():
        shutil.rmtree(driving)
    synthesize(driving, people=1, clips_per_person=1, frames=args.frames, size=256, seed=args.seed,
               test_people=1)
    for gt in driving.glob("*/*/gt"):  # ground truth is for evaluation; the demo needs none
        shutil.rmtree(gt)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
