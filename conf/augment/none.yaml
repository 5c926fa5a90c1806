# @package data
# No augmentation (the default). Other presets: standard, cutpaste, cutpaste_standard.
augment: null
