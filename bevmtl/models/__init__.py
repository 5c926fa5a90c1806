"""Networks: BEVDetNet blocks and backbone, residual layer, multi-task model (torch only)."""
