"""BEV semantic segmentation as a bevmtl task plugin.

* ``bev_semseg.head.BEVSemSegHead``: the torch-only head (no Lightning, Hydra or torchmetrics);
* ``bev_semseg.fields.SemanticCells``: per-cell class labels computed in the data workers;
* ``bev_semseg.task.BEVSemSegTask``: targets, loss, metrics, decoding and deployment hooks.

Nothing is imported here, so ``import bev_semseg.head`` stays light.
"""

__version__ = "0.1.0"
