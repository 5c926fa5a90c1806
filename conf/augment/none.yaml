# @package data
# No augmentation (the default). Other presets: standard, flip, cutpaste, cutpaste_standard,
# frozen, occlusion.
augment: null
