# @package tasks.bev_semseg
# BEV semantic segmentation (plugin bevmtl-bev-semseg) on the shared backbone's stride-1
# features: needs a backbone (backbone=bevdetnet). Cell labels: majority class of the labelled
# points of frame t in each cell, 255 where none (bev_semseg.fields.SemanticCells; the task asks
# the data module for them). Select it with the other tasks: 'task=[detection,motion,bev_semseg]'.
_target_: bev_semseg.task.BEVSemSegTask
# a factory (_partial_): the task gives it the backbone's feature_key width and len(classes)
head:
  _target_: bev_semseg.head.BEVSemSegHead
  _partial_: true
  hidden_channels: 32
# logit order; a subset needs no new map (tasks.bev_semseg.classes=[road,vehicle])
classes: [road, sidewalk, terrain, building, vegetation, vehicle, person]
# class -> raw SemanticKITTI ids (semantic-kitti.yaml); the first id is what predictions are
# written back as. Ids listed nowhere are ignored: 0 unlabeled, 1 outlier, 49 other-ground,
# 80 pole, 81 traffic-sign, 99 other-object. Moving ids (252..259) map to their static class.
learning_map:
  road: [40, 44, 60]                                            # road, parking, lane-marking
  sidewalk: [48]
  terrain: [72]
  building: [50, 51, 52]                                        # building, fence, other-structure
  vegetation: [70, 71]                                          # vegetation, trunk
  vehicle: [10, 11, 13, 15, 16, 18, 20, 252, 256, 257, 258, 259]
  person: [30, 31, 32, 253, 254, 255]                           # person, bicyclist, motorcyclist
ignore_index: 255
# one cross-entropy weight per class, or null (all 1)
class_weights: null
feature_key: out
metrics_on_train: true
