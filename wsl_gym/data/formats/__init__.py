"""Readers and a writer for scenario files: the VOC devkit layout, COCO-JSON, YCB-Video."""

from .coco import load_coco
from .voc import VocWriter, load_voc, verify_checksums
from .ycb import load_ycb

__all__ = ["VocWriter", "load_coco", "load_voc", "load_ycb", "verify_checksums"]
