"""Evaluation: gIoU/cIoU metrics, the one subset -> masks -> IoU runner, folders of predicted
masks, and the quickstart run that scores the box-fill baseline."""
