"""Score a policy under perturbations: `python eval.py ckpt=PATH|expert|random benchmark=NAME [episodes=N] [workers=W]`.

Writes <run dir>/eval/<benchmark>/results.{json,md}, episodes.jsonl, videos/ and radar.png, and
TensorBoard events to <run dir>/tb (conf/eval.yaml; the rollout settings are conf/rollout/, shared
with train.py's evaluation after training; docs/design.md §7).
"""

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from anchoralign.evaluation.run import main as run_eval

    run_eval(cfg)


if __name__ == "__main__":
    main()
