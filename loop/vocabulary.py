"""ORB features and a bag-of-words vocabulary (scikit-learn k-means over ORB bits), TF-IDF vectors.

Words are binary centroids (k-means over the 256 unpacked bits of ORB descriptors, each centroid rounded
to bits), so assigning a descriptor is a Hamming nearest-neighbour search. The vocabulary file is a small
`.npz`: packed centroids (K, 32) uint8 and the inverse document frequency of each word (K,).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dinovo_slam.errors import DinovoError

ORB_FEATURES = 1000
ORB_BITS = 256
DEFAULT_WORDS = 1000
TRAIN_FEATURES_PER_IMAGE = 200  # descriptors per training image fed to k-means (keeps training quick)
DEFAULT_VOCABULARY = Path(__file__).resolve().parent / "data" / "orb_vocab_1000.npz"
VOCAB_FORMAT = 1


class VocabularyError(DinovoError):
    """A vocabulary file is missing or not one this module wrote."""


@dataclass
class OrbFeatures:
    xy: np.ndarray  # (N, 2) float64 pixels
    desc: np.ndarray  # (N, 32) uint8


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def orb_features(gray: np.ndarray, n: int = ORB_FEATURES) -> OrbFeatures:
    orb = cv2.ORB_create(nfeatures=int(n))
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or not kps:
        return OrbFeatures(np.zeros((0, 2)), np.zeros((0, 32), np.uint8))
    return OrbFeatures(np.array([k.pt for k in kps], dtype=np.float64), desc)


def _bits(desc: np.ndarray) -> np.ndarray:
    return np.unpackbits(desc, axis=1).astype(np.float32)


class Vocabulary:
    def __init__(self, words_packed: np.ndarray, idf: np.ndarray) -> None:
        if words_packed.ndim != 2 or words_packed.shape[1] != ORB_BITS // 8 or idf.shape != (len(words_packed),):
            raise VocabularyError(f"vocabulary arrays have wrong shapes {words_packed.shape}, {idf.shape}")
        self.words_packed = words_packed.astype(np.uint8)
        self.idf = idf.astype(np.float64)
        self._bits = _bits(self.words_packed)
        self._ones = self._bits.sum(axis=1)

    @property
    def size(self) -> int:
        return int(self.words_packed.shape[0])

    def assign(self, desc: np.ndarray) -> np.ndarray:
        """Nearest word (Hamming) of each descriptor."""
        if desc.shape[0] == 0:
            return np.zeros((0,), np.int64)
        b = _bits(desc)
        hamming = b.sum(axis=1, keepdims=True) + self._ones[None, :] - 2.0 * (b @ self._bits.T)
        return np.argmin(hamming, axis=1)

    def bow(self, desc: np.ndarray) -> np.ndarray:
        """The L1-normalised TF-IDF vector (K,) of an image's descriptors."""
        v = np.bincount(self.assign(desc), minlength=self.size).astype(np.float64) * self.idf
        total = v.sum()
        return v / total if total > 0 else v

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, words=self.words_packed, idf=self.idf, format=np.array(VOCAB_FORMAT))
        return path

    @staticmethod
    def load(path: str | Path | None = None) -> "Vocabulary":
        path = Path(path) if path else DEFAULT_VOCABULARY
        if not path.is_file():
            raise VocabularyError(f"vocabulary file not found: {path} (build one with `dinovo vocab IMAGES... OUT`)")
        try:
            with np.load(path) as z:
                if int(z["format"]) != VOCAB_FORMAT:
                    raise VocabularyError(f"{path}: vocabulary format {int(z['format'])}, expected {VOCAB_FORMAT}")
                return Vocabulary(z["words"], z["idf"])
        except (KeyError, ValueError, OSError) as exc:
            raise VocabularyError(f"{path}: not a vocabulary file ({exc})") from exc


def bow_score(a: np.ndarray, b: np.ndarray) -> float:
    """DBoW's L1 score of two L1-normalised vectors: 1 - |a - b|_1 / 2, in [0, 1]."""
    return float(1.0 - 0.5 * np.abs(a - b).sum())


def train_vocabulary(images: Iterable[np.ndarray], words: int = DEFAULT_WORDS, seed: int = 0,
                     per_image: int = TRAIN_FEATURES_PER_IMAGE) -> Vocabulary:
    """k-means (MiniBatchKMeans) over the ORB bits of `images`; IDF from the same images."""
    from sklearn.cluster import MiniBatchKMeans

    rng = np.random.default_rng(seed)
    per_img: list[np.ndarray] = []
    for img in images:
        f = orb_features(to_gray(img))
        if f.desc.shape[0]:
            per_img.append(f.desc)
    if not per_img:
        raise VocabularyError("no ORB features in the training images")
    sample = np.concatenate([d[rng.permutation(len(d))[:per_image]] for d in per_img])
    k = min(int(words), len(sample))
    km = MiniBatchKMeans(n_clusters=k, random_state=seed, batch_size=4096, n_init=1, max_iter=20, init="random")
    km.fit(_bits(sample))
    packed = np.packbits(km.cluster_centers_ > 0.5, axis=1)
    vocab = Vocabulary(packed, np.ones(k))
    docs = np.zeros(k)
    for d in per_img:
        docs[np.unique(vocab.assign(d))] += 1
    vocab.idf = np.log(len(per_img) / np.maximum(docs, 1.0))
    return vocab


def build_vocabulary_from_files(paths: Sequence[str | Path], out: str | Path, words: int = DEFAULT_WORDS,
                                seed: int = 0) -> Path:
    """`dinovo vocab IMAGES... OUT`: image files or folders of images -> a vocabulary file."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(q for q in p.rglob("*") if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        elif p.is_file():
            files.append(p)
        else:
            raise VocabularyError(f"no such image or folder: {p}")
    if not files:
        raise VocabularyError("no images given")

    def read():
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise VocabularyError(f"cannot read image {f}")
            yield img

    return train_vocabulary(read(), words, seed).save(out)
