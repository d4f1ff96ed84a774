"""The semantic Lightning module: the head (+ a trainable mapper in from-scratch mode) and its losses.

Its batches come from :mod:`finetune.datamodule` (cached neural maps, or raw tiles for the mapper); the best
state is kept by :class:`finetune.callbacks.KeepBest`.
"""

from __future__ import annotations

import lightning as L
import torch
from torch import Tensor

from snapseg.data.classes import NO_SURFACE
from snapseg.infra.checkpoints import rng_states, set_rng_states

from .head import ClassWeights, SemanticHead, flip_maps, random_flips, semantic_losses


class SemanticModule(L.LightningModule):
    """Head (+ a trainable mapper in from-scratch mode) with the masked, weighted losses.

    ``mapper``: None for cached frozen maps; a NeuralMapper trained end to end otherwise.
    Random x/y flips (per example) are applied to the neural map, its validity and the labels together.
    """

    def __init__(
        self,
        head: SemanticHead,
        weights: ClassWeights | None = None,
        lr: float = 1e-3,
        mapper: torch.nn.Module | None = None,
        flips: bool = True,
        seed: int = 0,
    ):
        super().__init__()
        self.head, self.mapper = head, mapper
        self.weights = weights or ClassWeights.uniform()
        self.lr, self.flips = lr, flips
        self.flip_generator = torch.Generator().manual_seed(seed)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["flip_generator"] = self.flip_generator.get_state()
        checkpoint["rng_states"] = rng_states()  # modality dropout of a trained-from-scratch mapper

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.flip_generator.set_state(checkpoint["flip_generator"])
        set_rng_states(checkpoint["rng_states"])

    def neural_maps(self, batch: dict) -> tuple[Tensor, Tensor]:
        """(B, C, R, W) features and (B, R, W) validity of a batch (cached, or built by the mapper)."""
        if "features" in batch:
            return batch["features"], batch["valid"]
        maps = [
            self.mapper.build_map(tile, views, aerial, train=self.training) for tile, views, aerial in batch["inputs"]
        ]
        return torch.stack([m.features for m in maps]), torch.stack([m.valid for m in maps])

    def step(self, batch: dict, flip: bool) -> dict[str, Tensor]:
        feats, valid = self.neural_maps(batch)
        surface = torch.where(valid, batch["surface"], torch.full_like(batch["surface"], NO_SURFACE))
        mask = batch["object_mask"] & valid
        maps = {"features": feats, "valid": valid, "surface": surface, "objects": batch["objects"], "mask": mask}
        if flip:
            maps = flip_maps(maps, *random_flips(feats.shape[0], self.flip_generator))
        s_logits, o_logits = self.head(maps["features"], maps["valid"])
        return semantic_losses(s_logits, o_logits, maps["surface"], maps["objects"], maps["mask"], self.weights)

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        losses = self.step(batch, self.flips)
        bs = len(batch["key"])
        for k, v in losses.items():
            self.log(f"train/{k}", v, batch_size=bs, prog_bar=k == "total")
        return losses["total"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        losses = self.step(batch, False)
        for k, v in losses.items():
            self.log(
                f"val/{k if k != 'total' else 'loss'}",
                v,
                batch_size=len(batch["key"]),
                prog_bar=k == "total",
                sync_dist=True,
            )

    def configure_optimizers(self):
        return torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=self.lr)
