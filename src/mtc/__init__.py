"""mtc: MTC-RCNN, the Multi-Modality Task Cascade for 3D object detection, in Lightning + Hydra."""

__version__ = "0.1.0"
