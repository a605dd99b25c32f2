"""A worker function for tests/test_dataset.py that kills its process on one recording (as an SDK abort would)."""

import os

from perception.dataset import _eval_group


def crash_on_corrupt(samples, *args):
    if samples[0].recording is not None and samples[0].recording.name == "corrupt.db3":
        os.abort()
    return _eval_group(samples, *args)
