"""Datasets: RAGNet subsets, the synthetic stand-in, box-point prompts and grain pipelines."""
