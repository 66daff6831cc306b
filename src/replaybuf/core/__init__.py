"""The layer under the buffers: backing, column storage, lanes, generators, trees, kernels."""
