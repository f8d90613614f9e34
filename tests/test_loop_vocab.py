"""Bag-of-words vocabulary: training, file round trip, the `dinovo vocab` command, TF-IDF retrieval."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.loop.vocabulary import (DEFAULT_VOCABULARY, Vocabulary, VocabularyError, bow_score,
                                         orb_features, train_vocabulary)

W, H, PLACES, WORDS = 320, 160, 8, 64


def place(k: int) -> np.ndarray:
    """A distinct textured 'place': random rectangles, circles and lines drawn from seed k."""
    rng = np.random.default_rng(100 + k)
    img = np.full((H + 40, W + 40), 128, np.uint8)
    for _ in range(60):
        x, y = rng.integers(0, W + 40, 2)
        c = int(rng.integers(0, 256))
        shape = rng.integers(3)
        if shape == 0:
            cv2.rectangle(img, (int(x), int(y)), (int(x + rng.integers(5, 40)), int(y + rng.integers(5, 40))), c, -1)
        elif shape == 1:
            cv2.circle(img, (int(x), int(y)), int(rng.integers(3, 20)), c, -1)
        else:
            cv2.line(img, (int(x), int(y)), tuple(int(v) for v in rng.integers(0, W + 40, 2)), c, 2)
    return img


def view(img: np.ndarray, dx: int, dy: int, noise: float, seed: int) -> np.ndarray:
    crop = img[20 + dy:20 + dy + H, 20 + dx:20 + dx + W].astype(np.float64)
    crop += np.random.default_rng(seed).normal(0, noise, crop.shape)
    return np.clip(crop, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def vocab() -> Vocabulary:
    return train_vocabulary([view(place(k), 0, 0, 0, k) for k in range(PLACES)], words=WORDS, seed=0)


def test_trained_vocabulary_round_trips(vocab: Vocabulary, tmp_path: Path) -> None:
    assert vocab.size == WORDS
    path = vocab.save(tmp_path / "v.npz")
    back = Vocabulary.load(path)
    np.testing.assert_array_equal(back.words_packed, vocab.words_packed)
    np.testing.assert_allclose(back.idf, vocab.idf)
    d = orb_features(view(place(0), 0, 0, 0, 0)).desc
    np.testing.assert_array_equal(back.assign(d), vocab.assign(d))


def test_assignment_is_the_hamming_nearest_word(vocab: Vocabulary) -> None:
    d = orb_features(view(place(1), 0, 0, 0, 1)).desc[:50]
    bits = np.unpackbits(d, axis=1).astype(int)
    words = np.unpackbits(vocab.words_packed, axis=1).astype(int)
    brute = np.argmin(np.abs(bits[:, None, :] - words[None, :, :]).sum(-1), axis=1)
    dist = np.abs(bits[:, None, :] - words[None, :, :]).sum(-1)
    chosen = dist[np.arange(len(d)), vocab.assign(d)]
    np.testing.assert_array_equal(chosen, dist[np.arange(len(d)), brute])  # ties may pick another word


def test_tfidf_ranks_the_revisited_place_first(vocab: Vocabulary) -> None:
    db = [vocab.bow(orb_features(view(place(k), 0, 0, 0, k)).desc) for k in range(PLACES)]
    for k in (2, 5):
        q = vocab.bow(orb_features(view(place(k), 6, 4, 4.0, 50 + k)).desc)  # moved a little, noisy
        scores = [bow_score(q, v) for v in db]
        assert int(np.argmax(scores)) == k
        others = sorted(scores[i] for i in range(PLACES) if i != k)
        assert scores[k] > others[-1] + 0.05


def test_bow_vectors_are_l1_normalised(vocab: Vocabulary) -> None:
    v = vocab.bow(orb_features(view(place(3), 0, 0, 0, 3)).desc)
    assert v.sum() == pytest.approx(1.0)
    assert bow_score(v, v) == pytest.approx(1.0)
    assert vocab.bow(np.zeros((0, 32), np.uint8)).sum() == 0.0


def test_vocab_command_writes_a_file_that_loads(tmp_path: Path) -> None:
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for k in range(3):
        assert cv2.imwrite(str(imgs / f"{k:03d}.png"), view(place(k), 0, 0, 0, k))
    out = tmp_path / "vocab.npz"
    exe = Path(sys.executable).parent / "dinovo"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    r = subprocess.run([*cmd, "vocab", str(imgs / "000.png"), str(imgs), str(out), "--words", "16"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    v = Vocabulary.load(out)
    assert v.size == 16 and np.isfinite(v.idf).all()


def test_missing_or_foreign_vocabulary_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(VocabularyError, match="not found"):
        Vocabulary.load(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, something=np.zeros(3))
    with pytest.raises(VocabularyError):
        Vocabulary.load(bad)


def test_shipped_vocabulary_loads_and_is_small() -> None:
    assert DEFAULT_VOCABULARY.is_file()
    assert DEFAULT_VOCABULARY.stat().st_size < 2_000_000
    v = Vocabulary.load()
    assert v.size >= 500 and (v.idf >= 0).all()


def test_the_detectors_database_scores_are_dbow_scores(vocab: Vocabulary) -> None:
    """The detector's inverted-file scoring reads only the query's words; it must equal DBoW's L1 score
    against every entry, an image with no features included, across the database's growth."""
    from dinovo_slam.config import LoopConfig
    from dinovo_slam.loop.classical import ClassicalDetector
    from dinovo_slam.types import Intrinsics

    det = ClassicalDetector(LoopConfig(), Intrinsics(200.0, 200.0, W / 2, H / 2), vocab)
    bows = [vocab.bow(orb_features(view(place(k % PLACES), k % 5, k % 3, 2.0, k)).desc) for k in range(70)]
    bows[7] = np.zeros(vocab.size)  # a blank image: no words
    for k, b in enumerate(bows):
        det._append(k, b)  # 70 entries: the word-major table grows past its first 64 columns
    for q in (bows[3], bows[7], bows[50]):
        expected = np.array([bow_score(q, b) for b in bows])
        assert np.allclose(det.scores(q), expected, atol=1e-12)
