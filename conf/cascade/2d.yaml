# The Painter alone: the 2D-only DeepLabV3+ baseline of Tables 5 and 7 (the network that paints the points).
name: 2d
stages: [painter]
