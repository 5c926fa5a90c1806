"""Hydra configs of the bev_semseg plugin, found as ``pkg://bev_semseg.conf`` (search-path
plugin ``hydra_plugins.bev_semseg_searchpath``): ``task=bev_semseg``,
``experiment=three_tasks``."""
