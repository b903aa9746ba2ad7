"""Shared test settings."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _single_thread():
    """One intra-op thread: on a shared 2-core machine, 2 OpenMP threads run the tiny models'
    small convolutions more than 10x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A one-clip synthetic dataset (64 px, 8 frames, with ground truth) shared by the tests."""
    from vfa.synthetic.clips import synthesize

    root = tmp_path_factory.mktemp("flowworld")
    # 3 fps: 8 frames span 2.7 s of talking and head motion, so pairs move by 1-4 px
    synthesize(root, people=1, clips_per_person=1, frames=8, size=64, seed=5, test_people=0,
               n_vertices=2000, progress=False, fps=3.0)
    return root
