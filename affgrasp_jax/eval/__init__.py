"""Evaluation: gIoU/cIoU metrics and the segmentation pipeline."""
