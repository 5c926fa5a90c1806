# @package data
# No augmentation (the default). Other presets: standard, cutpaste, cutpaste_standard, frozen,
# occlusion.
augment: null
