"""Identities from a folder of photos: quality filter and a train/test split by photo.

Every photo that passes the filter becomes a face template (:func:`~vfa.synthetic.template.face_template`:
MediaPipe's mesh on the photo's own landmarks, the photo as texture). The filter keeps a photo when

- MediaPipe finds a face;
- the face is large enough: at least :data:`MIN_FACE_PX` pixels between the cheek landmarks
  234 and 454 (after the photo is scaled to at most 1024 pixels);
- it is frontal enough: the face's normal within :data:`MAX_TURN_DEG` of the camera axis in yaw
  and in pitch (a turned face gives a template whose far side is stretched texture);
- its mouth is near closed and its eyes open (the rest shape is where every expression starts:
  an open mouth or shut eyes at rest would make the rig's jaw and blinks wrong). A smile or a
  frown stays in the rest shape as an offset the rig's expressions add to.

The split is by person: photos of one person (dlib's 128-d face embedding, offline through
``face_recognition_models``, closer than :data:`SAME_PERSON_DISTANCE`, dlib's own threshold) form
one group, and a group is in the test split or the train split, never both, chosen by a hash of
the group's first file name (stable when photos are added), about ``test_fraction`` of the usable
photos.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
MIN_FACE_PX = 80.0
MAX_TURN_DEG = 25.0
#: inner-lip gap (landmarks 13, 14) over the face width above which the mouth counts as open
MAX_MOUTH_OPEN = 0.08
#: eye opening (lid landmarks 159-145 / 386-374) over the eye's width below which it counts as shut
MIN_EYE_OPEN = 0.12
#: dlib face-embedding distance below which two photos show the same person (dlib's threshold)
SAME_PERSON_DISTANCE = 0.6


@dataclass(frozen=True)
class PhotoCheck:
    """The filter's measurements of one photo and its verdict (``reasons`` empty = usable)."""

    path: str
    face_px: float
    yaw_deg: float
    pitch_deg: float
    mouth_open: float
    eye_open: float
    reasons: tuple[str, ...]

    @property
    def usable(self) -> bool:
        return not self.reasons

    def to_dict(self) -> dict:
        return asdict(self)


def face_measures(lm: np.ndarray) -> dict:
    """Size, turn, mouth and eye opening of MediaPipe landmarks ``(478, 3)`` in the photo frame
    (pixels; z in pixels of the width, smaller = nearer)."""
    from vfa.synthetic.template import photo_to_head

    lm = np.asarray(lm, dtype=np.float64)
    width = float(np.linalg.norm(lm[454, :2] - lm[234, :2]))
    rot = photo_to_head(lm)[:3, :3]
    normal = rot[2] / np.linalg.norm(rot[2])  # the head's +z (out of the face) in photo coordinates
    toward = -normal[2]  # photo z grows away from the camera
    yaw = float(np.degrees(np.arctan2(normal[0], toward)))
    pitch = float(np.degrees(np.arctan2(-normal[1], toward)))
    w3 = np.linalg.norm(lm[454] - lm[234])
    mouth = float(np.linalg.norm(lm[13] - lm[14]) / w3)
    eyes = [np.linalg.norm(lm[a] - lm[b]) / np.linalg.norm(lm[c] - lm[d])
            for a, b, c, d in ((159, 145, 33, 133), (386, 374, 362, 263))]
    return {"face_px": width, "yaw_deg": yaw, "pitch_deg": pitch, "mouth_open": mouth,
            "eye_open": float(min(eyes))}


def check_photo(path, landmarks: np.ndarray | None) -> PhotoCheck:
    """The filter's verdict on ``path`` given its landmarks (None: no face found)."""
    if landmarks is None:
        return PhotoCheck(str(path), 0.0, 0.0, 0.0, 0.0, 0.0, ("no face found",))
    m = face_measures(landmarks)
    reasons = []
    if m["face_px"] < MIN_FACE_PX:
        reasons.append(f"face {m['face_px']:.0f} px wide (< {MIN_FACE_PX:.0f})")
    if abs(m["yaw_deg"]) > MAX_TURN_DEG or abs(m["pitch_deg"]) > MAX_TURN_DEG:
        reasons.append(f"turned (yaw {m['yaw_deg']:.0f}, pitch {m['pitch_deg']:.0f} deg)")
    if m["mouth_open"] > MAX_MOUTH_OPEN:
        reasons.append(f"mouth open ({m['mouth_open']:.2f} of the face width)")
    if m["eye_open"] < MIN_EYE_OPEN:
        reasons.append(f"eyes shut ({m['eye_open']:.2f})")
    return PhotoCheck(str(path), **{k: round(v, 4) for k, v in m.items()}, reasons=tuple(reasons))


def list_photos(folder) -> list[Path]:
    """Image files directly in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder of photos")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def holdout_rank(path) -> float:
    """A stable number in [0, 1) from the photo's file name: the photos with the lowest ranks form
    the test split."""
    h = hashlib.sha256(Path(path).name.encode()).digest()
    return int.from_bytes(h[:8], "little") / 2.0 ** 64


def _dlib_models():
    """dlib's 5-point shape predictor and face-embedding network from ``face_recognition_models``."""
    import dlib

    from vfa.data.preprocess import dlib_models_dir

    models = dlib_models_dir()
    return (dlib.shape_predictor(str(models / "shape_predictor_5_face_landmarks.dat")),
            dlib.face_recognition_model_v1(str(models / "dlib_face_recognition_resnet_model_v1.dat")))


def face_embedding(image: np.ndarray, landmarks: np.ndarray, models=None) -> np.ndarray:
    """dlib's 128-d identity embedding of the face at MediaPipe ``landmarks (478, 3)`` in
    ``image (H, W, 3) uint8``."""
    import dlib

    sp, rec = models or _dlib_models()
    lo, hi = landmarks[:468, :2].min(0), landmarks[:468, :2].max(0)
    rect = dlib.rectangle(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
    img = np.ascontiguousarray(image[..., :3])
    return np.asarray(rec.compute_face_descriptor(img, sp(img, rect)), dtype=np.float64)


def group_people(embeddings: np.ndarray, threshold: float = SAME_PERSON_DISTANCE) -> np.ndarray:
    """Person label ``(N,)`` of each embedding ``(N, 128)``: the connected components of the graph
    linking embeddings closer than ``threshold`` (labels ordered by first appearance)."""
    from scipy.sparse.csgraph import connected_components

    e = np.asarray(embeddings, dtype=np.float64)
    if len(e) == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.linalg.norm(e[:, None] - e[None], axis=-1)
    _, lab = connected_components(d < threshold, directed=False)
    first = {}
    return np.array([first.setdefault(l, len(first)) for l in lab], dtype=np.int64)


@dataclass
class PhotoSplit:
    """The usable photos of a folder, split by photo; ``checks`` holds every photo's verdict."""

    train: list[str]
    test: list[str]
    checks: list[PhotoCheck]
    people: dict  # photo path -> person label (photos of one person share it)

    def pool(self, split: str) -> tuple[str, ...]:
        return tuple(self.train if split == "train" else self.test)

    def to_dict(self) -> dict:
        return {"train": self.train, "test": self.test,
                "rejected": {c.path: list(c.reasons) for c in self.checks if not c.usable},
                "people": self.people,
                "filter": {"min_face_px": MIN_FACE_PX, "max_turn_deg": MAX_TURN_DEG,
                           "max_mouth_open": MAX_MOUTH_OPEN, "min_eye_open": MIN_EYE_OPEN},
                "measures": {c.path: {k: v for k, v in c.to_dict().items() if k not in ("path", "reasons")}
                             for c in self.checks}}

    @classmethod
    def read(cls, path) -> "PhotoSplit":
        """The split a world wrote (:meth:`write`); the checks keep only the rejected photos."""
        d = json.loads(Path(path).read_text())
        checks = [PhotoCheck(p, 0.0, 0.0, 0.0, 0.0, 0.0, tuple(r)) for p, r in d.get("rejected", {}).items()]
        return cls(train=list(d["train"]), test=list(d["test"]), checks=checks,
                   people={k: int(v) for k, v in d.get("people", {}).items()})

    def write(self, path) -> None:
        from vfa.errors import atomic_path

        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(self.to_dict(), indent=1))


def split_photos(folder, test_fraction: float = 0.2, min_test: int = 1, progress: bool = True) -> PhotoSplit:
    """Run MediaPipe and the filter on every photo in ``folder``, group the usable ones by person
    (:func:`group_people`) and split the people.

    Whole people go to the test split in :func:`holdout_rank` order until it holds about
    ``test_fraction`` of the usable photos (at least ``min_test`` people when two or more are
    known); the rest is the train split.
    """
    from tqdm import tqdm

    from vfa.synthetic.template import load_photo, photo_landmarks

    checks, embeddings, models = [], {}, _dlib_models()
    for p in tqdm(list_photos(folder), desc="photos", unit="photo", disable=not progress):
        try:
            lm = photo_landmarks(str(p))
        except ValueError:
            lm = None
        except OSError as e:  # unreadable image
            checks.append(PhotoCheck(str(p), 0.0, 0.0, 0.0, 0.0, 0.0, (f"unreadable: {e}",)))
            continue
        c = check_photo(p, lm)
        checks.append(c)
        if c.usable:
            embeddings[c.path] = face_embedding(load_photo(c.path), lm, models)
    usable = list(embeddings)
    labels = group_people(np.stack([embeddings[p] for p in usable])) if usable else []
    people = {p: int(l) for p, l in zip(usable, labels)}
    groups = {}
    for p in usable:
        groups.setdefault(people[p], []).append(p)
    order = sorted(groups.values(), key=lambda g: holdout_rank(g[0]))
    test: list[str] = []
    if len(order) >= 2:
        target = max(1.0, test_fraction * len(usable))
        for i, g in enumerate(order[:-1]):  # the last person always trains
            if len(test) >= target and i >= min_test:
                break
            test += g
    train = [p for p in usable if p not in set(test)]
    return PhotoSplit(train=sorted(train), test=sorted(test), checks=checks, people=people)
