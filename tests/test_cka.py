"""Linear CKA: the appendix formula's invariances, its Gram form, and a real-model sanity check."""

import numpy as np
import pytest
import torch

from anchoralign.analysis.cka import FeatureAccumulator, linear_cka, text_token_features


def _reference_cka(x, y):
    """The appendix's HSIC definition with explicit centring matrices (slow, obviously right)."""
    n = len(x)
    h = np.eye(n) - np.ones((n, n)) / n
    k, l_ = x @ x.T, y @ y.T
    hsic = lambda a, b: np.trace(a @ h @ b @ h) / (n - 1) ** 2  # noqa: E731
    return hsic(k, l_) / np.sqrt(hsic(k, k) * hsic(l_, l_))


def test_self_similarity_is_one_and_matches_hsic_definition():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 20))
    y = x @ rng.normal(size=(20, 30)) + 0.5 * rng.normal(size=(50, 30))
    assert linear_cka(x, x) == pytest.approx(1.0, abs=1e-12)
    assert linear_cka(x, y) == pytest.approx(_reference_cka(x, y), abs=1e-10)
    # n < d takes the Gram path; it must agree with the HSIC definition too
    xw = rng.normal(size=(10, 200))
    yw = xw[:, :100] + rng.normal(size=(10, 100))
    assert linear_cka(xw, yw) == pytest.approx(_reference_cka(xw, yw), abs=1e-10)


def test_invariant_to_orthogonal_transform_isotropic_scaling_and_shift():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(64, 16))
    q, _ = np.linalg.qr(rng.normal(size=(16, 16)))
    y = 3.7 * x @ q + 5.0
    assert linear_cka(x, y) == pytest.approx(1.0, abs=1e-10)
    # an anisotropic scaling is NOT an invariance
    assert linear_cka(x, x * np.linspace(0.1, 10, 16)) < 0.9


def test_independent_random_features_score_low():
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(500, 8)), rng.normal(size=(500, 8))
    assert linear_cka(x, y) < 0.05


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="same number of rows"):
        linear_cka(np.zeros((4, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="constant"):
        linear_cka(np.ones((4, 2)), np.random.default_rng(0).normal(size=(4, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        linear_cka(np.full((4, 2), np.nan), np.ones((4, 2)))


def test_text_token_pooling():
    h = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2)
    m = torch.tensor([[False, True, True], [True, False, False]])
    mean = text_token_features(h, m, "mean")
    assert torch.allclose(mean, torch.tensor([[3.0, 4.0], [6.0, 7.0]]))
    assert text_token_features(h, m, "tokens").shape == (3, 2)


def _tiny_transformer(seed: int):
    torch.manual_seed(seed)
    layer = torch.nn.TransformerEncoderLayer(d_model=32, nhead=4, dim_feedforward=64, batch_first=True, dropout=0.0)
    return torch.nn.TransformerEncoder(layer, num_layers=3, enable_nested_tensor=False).eval()


def _layer_states(model, x):
    states, h = [], x
    for lyr in model.layers:
        h = lyr(h)
        states.append(h)
    return states


def test_model_with_itself_is_one_and_random_init_is_well_below():
    """Real hidden states of a small transformer on structured inputs."""
    gen = torch.Generator().manual_seed(0)
    emb = torch.nn.Embedding(20, 32)
    with torch.no_grad():
        ids = torch.randint(0, 20, (64, 6), generator=gen)
        x = emb(ids)
        trained, other = _tiny_transformer(0), _tiny_transformer(123)
        acc_same, acc_other = FeatureAccumulator("tokens"), FeatureAccumulator("tokens")
        mask = torch.ones(64, 6, dtype=torch.bool)
        s_a = _layer_states(trained, x)
        acc_same.add(s_a, mask, _layer_states(trained, x), mask)
        acc_other.add(s_a, mask, _layer_states(other, torch.randn(64, 6, 32, generator=gen)), mask)
    same = acc_same.result()
    assert all(v == pytest.approx(1.0, abs=1e-9) for v in same.values)
    diff = acc_other.result()
    assert max(diff.values) < 0.5, diff.values
