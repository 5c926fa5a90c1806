# @package data
# Cut-and-paste motion first (on the compensated window), then the geometric augmentations.
defaults:
  - cutpaste
  - standard
  - _self_
