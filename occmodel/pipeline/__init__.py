"""The one loop over keyframes (frames -> prediction sources -> evaluation mask -> per-frame scores) and its uses: evaluating a split, writing a split's predictions."""
