"""What works on a trained run: session (load, render cache, CLIP cache, the checkpoint editor), rendering,
voting, queries, evaluation, export and batches. Uses ``method``, ``data``, ``io`` and ``core``."""
