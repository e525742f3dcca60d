"""The VQA-retention callback: scored at start and every N steps, logged, kept across resume."""

import lightning.pytorch as pl
import pytest
import torch
from torch import nn

from anchoralign.analysis.vqa_retention import VQARetention


class _Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(2, 1, bias=False)
        with torch.no_grad():
            self.backbone.weight.fill_(1.0)


class _Module(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.policy = _Policy()

    def training_step(self, batch, batch_idx):
        return (self.policy.backbone(batch[0]) - 0.0).pow(2).mean()  # pulls the weight towards 0: 'forgetting'

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(64, 2)), batch_size=4)


def _scorer(backbone):
    assert not backbone.training  # scored in eval mode
    return {"accuracy": float(backbone.weight.abs().mean().clamp(max=1.0))}


def test_callback_records_curve_and_logs(tmp_path):
    cb = VQARetention(every_n_steps=2, scorer=_scorer)
    logger = pl.loggers.CSVLogger(tmp_path)
    trainer = pl.Trainer(max_steps=6, callbacks=[cb], logger=logger, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    module = _Module()
    trainer.fit(module)
    assert [h["step"] for h in cb.history] == [0, 2, 4, 6]
    accs = [h["accuracy"] for h in cb.history]
    assert accs[0] == pytest.approx(1.0) and accs[-1] < accs[0]  # the toy objective 'forgets'
    assert cb.history[-1]["retention"] == pytest.approx(accs[-1] / accs[0])
    assert module.policy.backbone.training  # restored after scoring
    m = cb.metrics()
    assert m["vqa_accuracy_start"] == accs[0] and len(m["vqa_curve"]) == 4
    logged = (tmp_path / "lightning_logs" / "version_0" / "metrics.csv").read_text()
    assert "val/vqa_accuracy" in logged
    # resume keeps the curve
    cb2 = VQARetention(every_n_steps=2, scorer=_scorer)
    cb2.load_state_dict(cb.state_dict())
    assert cb2.history == cb.history


def test_bad_config_and_bad_module_are_named():
    with pytest.raises(ValueError, match="every_n_steps"):
        VQARetention(every_n_steps=0)
    cb = VQARetention(scorer=_scorer, backbone_attr="model.vlm")

    class T:
        global_step, global_rank, loggers = 0, 0, []

    with pytest.raises(AttributeError, match="backbone_attr"):
        cb._score(T(), _Module())


def test_run_checkpoints_orders_steps_and_drops_duplicate_last(tmp_path):
    from anchoralign.analysis.vqa_retention import run_checkpoints

    ck = tmp_path / "checkpoints"
    ck.mkdir()
    for name, step in (("step_000500.ckpt", 500), ("step_000250.ckpt", 250), ("last.ckpt", 500)):
        torch.save({"global_step": step}, ck / name)
    got = run_checkpoints(str(tmp_path))
    assert [s for s, _ in got] == [250, 500] and got[1][1].endswith("step_000500.ckpt")
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        run_checkpoints(str(tmp_path / "nothing"))
