"""models.seeding.own_seed: draws from its own seed, the run's generator untouched."""

import torch

from anchoralign.models.seeding import own_seed


def test_own_seed_draws_from_its_seed_and_leaves_the_run_generator_alone():
    torch.manual_seed(3)
    expected_after = torch.rand(4)
    torch.manual_seed(11)
    expected_inside = torch.rand(4)

    torch.manual_seed(3)
    with own_seed(11):
        inside = torch.rand(4)
        again = torch.rand(4)
    after = torch.rand(4)
    assert torch.equal(inside, expected_inside) and not torch.equal(again, inside)
    assert torch.equal(after, expected_after)  # as if the block had not run
