"""Serve a trained policy over a websocket (openpi-compatible): `python serve.py policy=PATH port=8000`.

PATH: an export/ folder of a train.py run (or a Lightning .ckpt). Clients: `openpi-client`'s
WebsocketClientPolicy, anchoralign.serving.client, or `python eval.py policy=ws://HOST:PORT benchmark=...`
(conf/serve.yaml; src/anchoralign/serving/server.py has the protocol).
"""

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="serve", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from anchoralign.serving.server import main as serve

    serve(cfg)


if __name__ == "__main__":
    main()
