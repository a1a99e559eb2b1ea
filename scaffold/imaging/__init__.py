"""CT image analysis: volumes, segmentation, trabecular morphometry, texture, profiles, maps.

The compute floor of ``scaffold analyze``. Modules here take NumPy arrays (and Warp for the
per-voxel kernels), validate them and return arrays or frozen results; reading and writing files
lives in :mod:`scaffold.io.images`, :mod:`scaffold.io.maps` and :mod:`scaffold.io.figures`.

* :mod:`~scaffold.imaging.volume` -- :class:`Volume`, a grey-value array ``[z, y, x]`` with its
  voxel size in mm, and :class:`LazyVolume`, a scan left on disk and read slab by slab;
* :mod:`~scaffold.imaging.segment` -- bone/pore segmentation (Otsu, a number, multi-Otsu, and
  the gradient-coincidence threshold of Shi et al. 2018, section II);
* :mod:`~scaffold.imaging.morphometry` -- BV/TV, local thickness (Tb.Th, Tb.Sp), Tb.N, BS/BV,
  Euler characteristic, Conn.D, degree of anisotropy, pore sizes and interconnectivity, and the
  seed's MTPT, TBV, TN;
* :mod:`~scaffold.imaging.texture` -- GLCM features with IBSI naming;
* :mod:`~scaffold.imaging.profiles` -- quantisation, mean profiles and the adaptive segmented
  Bezier fit of Ahsan et al. (Algorithm 1);
* :mod:`~scaffold.imaging.porosity_map` -- moving-window porosity maps (Warp kernels);
* :mod:`~scaffold.imaging.distance` -- the exact Euclidean distance transform, one pass per
  axis (Warp kernels; a slab has the whole volume's values wherever its halo suffices);
* :mod:`~scaffold.imaging.bricks` -- z-bricks with halos and every measure split into parts
  that add up to the whole volume's answer;
* :mod:`~scaffold.imaging.thickness` -- local thickness brick by brick, exact across seams;
* :mod:`~scaffold.imaging.analysis` -- :func:`analyze`, the whole analysis of a scan of any
  size, brick by brick.

Importing this package is cheap: scikit-image, SciPy and Warp are imported by the modules (or
functions) that use them.
"""
