"""Label-quality evaluation against ground truth."""
