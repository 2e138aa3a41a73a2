"""Tests of the seeded image-wise and object-wise train/test splits."""

from __future__ import annotations

import numpy as np
import pytest

from aegdn_core.datasets import Split, image_wise_split, object_wise_split

CORNELL_IMAGES = 885
RANDOM_OBJECT_LISTS = 200


def assert_partition(split: Split, n_samples: int) -> None:
    assert not set(split.train) & set(split.test)
    assert sorted(split.train + split.test) == list(range(n_samples))


def test_image_wise_split_is_a_partition_of_all_samples() -> None:
    assert_partition(image_wise_split(CORNELL_IMAGES), CORNELL_IMAGES)


def test_image_wise_split_of_cornell_holds_one_tenth_rounded_half_up_for_test() -> None:
    split = image_wise_split(CORNELL_IMAGES)
    assert len(split.test) == 89
    assert len(split.train) == 796


def test_image_wise_split_is_the_same_for_the_same_seed() -> None:
    assert image_wise_split(100, 0.2, seed=3) == image_wise_split(100, 0.2, seed=3)


def test_image_wise_split_differs_between_seeds() -> None:
    assert image_wise_split(100, seed=1).test != image_wise_split(100, seed=2).test


def test_image_wise_test_set_is_not_simply_the_last_samples() -> None:
    assert image_wise_split(100).test != tuple(range(90, 100))


def test_split_sides_are_sorted_tuples() -> None:
    split = image_wise_split(50, seed=5)
    assert isinstance(split.test, tuple)
    assert list(split.train) == sorted(split.train)
    assert list(split.test) == sorted(split.test)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, 1.5])
def test_test_fraction_outside_the_open_unit_interval_is_rejected(fraction: float) -> None:
    with pytest.raises(ValueError, match=r"test_fraction must lie in \(0, 1\)"):
        image_wise_split(100, fraction)
    with pytest.raises(ValueError, match=r"test_fraction must lie in \(0, 1\)"):
        object_wise_split(["a", "b"], fraction)


def test_image_wise_split_that_would_leave_the_test_side_empty_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"of 4 samples leaves one side empty \(0 for test\)"):
        image_wise_split(4, 0.1)


def test_image_wise_split_that_would_leave_the_train_side_empty_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"of 2 samples leaves one side empty \(2 for test\)"):
        image_wise_split(2, 0.9)


def test_object_wise_split_keeps_each_object_on_one_side() -> None:
    object_ids = [f"obj{i // 4}" for i in range(40)]
    split = object_wise_split(object_ids, 0.25, seed=0)
    assert_partition(split, len(object_ids))
    test_objects = {object_ids[i] for i in split.test}
    assert len(test_objects) == 3
    assert not test_objects & {object_ids[i] for i in split.train}


def test_object_wise_split_has_no_object_on_both_sides_for_random_object_lists() -> None:
    rng = np.random.default_rng(2024)
    for _ in range(RANDOM_OBJECT_LISTS):
        n_objects = int(rng.integers(2, 30))
        n_samples = int(rng.integers(n_objects, 5 * n_objects + 1))
        # Every object appears at least once, the rest at random and in random order.
        object_ids = [
            f"o{k}"
            for k in rng.permutation(
                np.concatenate([np.arange(n_objects), rng.integers(0, n_objects, n_samples - n_objects)])
            )
        ]
        fraction = float(rng.uniform(0.5 / n_objects + 1e-9, 1.0 - 0.5 / n_objects - 1e-9))
        split = object_wise_split(object_ids, fraction, seed=int(rng.integers(1_000)))
        assert_partition(split, n_samples)
        train_objects = {object_ids[i] for i in split.train}
        test_objects = {object_ids[i] for i in split.test}
        assert train_objects
        assert test_objects
        assert not train_objects & test_objects


def test_object_wise_split_is_the_same_for_the_same_seed() -> None:
    object_ids = [f"obj{i % 17}" for i in range(120)]
    assert object_wise_split(object_ids, seed=4) == object_wise_split(object_ids, seed=4)


def test_object_wise_split_differs_between_seeds() -> None:
    object_ids = [f"obj{i % 50}" for i in range(200)]
    assert object_wise_split(object_ids, seed=1).test != object_wise_split(object_ids, seed=2).test


def test_object_wise_split_does_not_depend_on_the_order_of_samples() -> None:
    object_ids = [f"obj{i % 20}" for i in range(60)]
    reordered = object_ids[::-1]
    tested = {object_ids[i] for i in object_wise_split(object_ids, seed=9).test}
    tested_reordered = {reordered[i] for i in object_wise_split(reordered, seed=9).test}
    assert tested == tested_reordered


def test_object_wise_split_with_a_single_object_is_rejected() -> None:
    with pytest.raises(ValueError, match="of 1 objects leaves one side empty"):
        object_wise_split(["mug", "mug", "mug"], 0.5)
