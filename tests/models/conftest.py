"""Fixtures shared by the model tests."""
import pytest


@pytest.fixture(scope="module")
def data():
    """``models.train.TrainingData`` over the synthetic samplers (needs torch)."""
    pytest.importorskip("torch")
    from tests.models.synthetic import synthetic_training_data

    return synthetic_training_data()
