"""Where the kernels run: the device choice (``'cpu'``, ``'cuda'``, ``'cuda:N'``, ``'auto'``),
Warp's start-up, thread counts and the memory available. Every stage builds on it."""
