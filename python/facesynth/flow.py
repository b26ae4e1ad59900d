"""The hybrid shape + colour optical flow of the paper's non-rigid alignment (§3.3, eqs. 2-5).

``F_pq = G(λ1 F^S + λ2 F^T)`` (eq. 2): a flow from the displacement maps (S) and one from the
grey textures (T), each from SSD template matching of ``window`` x ``window`` templates at the
windows of highest matching quality W (eqs. 3-5), merged with λ1 = ``shape_weight`` and
λ2 = 1 - λ1, and made dense by normalised Gaussian smoothing G; then, beyond the paper, a
variational refinement on both modalities, coarse to fine.

Flows are (H, W, 2) float32 (dx, dy) in OpenCV's convention: pixel x of p goes to x + F(x)
in q, the quantity ``cv2.calcOpticalFlowFarneback(p, q, ...)`` returns.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import _core

__all__ = ["hybrid_flow", "matching_quality"]


def _texture(name: str, t: NDArray[np.float32]) -> NDArray[np.float32]:
    if not isinstance(t, np.ndarray):
        raise TypeError(f"{name}: expected a float32 numpy array, got {type(t).__name__}")
    if t.ndim == 2:
        return t[:, :, None]
    if t.ndim == 3 and (t.shape[2] == 1 or t.shape[2] >= 3):
        return t
    raise ValueError(f"{name}: expected shape (H, W), (H, W, 1) or (H, W, 3), got {t.shape}")


def matching_quality(image: NDArray[np.float32], *, window: int = 10) -> NDArray[np.float32]:
    """Matching quality W (equations 3-5) of every pixel's ``window`` x ``window`` window.

    ``W = sum |∇f| / η`` over the window, where |∇f| is the Euclidean norm of the
    central-difference gradient and η the grey-scale eccentricity of eq. 4 from the central
    moments of eq. 5, ``μ_ij = Σ (x|∇f| - x̄)^i (y|∇f| - ȳ)^j`` with ``x̄ = Σ x|∇f| / n`` and
    ``ȳ = Σ y|∇f| / m`` exactly as the paper writes them (the division by n and m, not by
    the mass, is the paper's). The coordinates x, y are relative to the window's centre, so W
    does not depend on where a window sits. η's denominator vanishes when the gradient mass
    lies on a line; it is regularised as ``(A + R + ε) / (A - R + ε)``, ``ε = 1e-6 A``, so such
    windows get a tiny W, and flat windows W = 0. The window of pixel (x, y) spans columns
    ``x - window//2`` to ``x - window//2 + window - 1`` (rows likewise); windows that leave the
    image or hold a pixel without a gradient (NaN, or next to NaN) get W = 0.

    The result is divided by its mean over the windows where it is positive, so maps in
    different units (millimetres, intensity) weigh alike.

    Parameters
    ----------
    image : ndarray, float32, shape (H, W) or (H, W, C)
        A displacement map (NaN for no data) or a texture (linear RGB, reduced to Rec. 709
        luminance).
    window : int
        Window side n = m in pixels (the paper's 10).

    Returns
    -------
    ndarray, float32, shape (H, W)
        W >= 0, mean 1 over its positive entries.

    Raises
    ------
    TypeError
        If ``image`` is not float32.
    ValueError
        If the window does not fit or no window holds valid, non-flat data.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> w = matching_quality(rng.random((32, 32), dtype=np.float32), window=6)
    >>> w.shape, bool(w[0, 0] == 0), round(float(w[w > 0].mean()), 3)
    ((32, 32), True, 1.0)
    """
    return _core.matching_quality(_texture("image", image), window=int(window))


def hybrid_flow(
    D_p: NDArray[np.float32],
    T_p: NDArray[np.float32],
    D_q: NDArray[np.float32],
    T_q: NDArray[np.float32],
    *,
    window: int = 10,
    fraction: float = 0.05,
    shape_weight: float = 0.5,
    search: int = 4,
    levels: int | None = None,
    sigma: float = 3.0,
    consistency: bool = True,
    refine: bool = True,
    refine_alpha: float = 0.05,
    refine_iterations: int = 5,
    refine_gradient: float = 1.0,
    refine_chroma: float = 1.0,
    refine_edge: float = 5.0,
    match_from: int | None = None,
    refine_from: int | None = None,
) -> NDArray[np.float32]:
    """Dense flow F_pq aligning frame p (D_p, T_p) to frame q (D_q, T_q), equation 2.

    At every level of an image pyramid, coarse to fine:

    1. At the levels ``>= match_from`` where a window fits: W (eqs. 3-5,
       :func:`matching_quality`) of p's displacement map and of p's grey texture; the top
       ``fraction`` of windows of each modality are its features.
    2. Each feature's ``window`` x ``window`` template of p is matched in q by SSD over
       ``[-search, search]²`` pixels around the position the coarser level predicts, then
       refined to sub-pixel precision (a parabola through the SSD, then Lucas-Kanade steps).
    3. With ``consistency``, q's window at the match is searched back in p over the same
       range; a match whose best return is more than a pixel from the feature is dropped.
    4. The matches' corrections to the prediction, weighted by λ1 = ``shape_weight`` (shape)
       or λ2 = 1 - λ1 (colour) times their W (each modality's mean W scaled to 1, so shape
       and colour weigh equally), are spread by normalised Gaussian smoothing G of
       ``sigma`` (plus fainter Gaussians of 4 and 16 sigma, so regions far from any
       feature follow the nearest ones) and added to the prediction: a field defined everywhere.
    5. With ``refine`` (the default), at the levels ``>= refine_from``: a variational
       refinement (Brox et al. 2004; the scheme of DeepFlow) of ``refine_iterations``
       warping iterations. Data terms, each robust (Charbonnier) and linearised about the
       current field: the gamma-encoded grey texture, its x and y gradients (weight
       ``refine_gradient``: gradient constancy), its chroma R' - G' and B' - G' (weight
       ``refine_chroma``: the lips differ from the skin far more in hue than in brightness),
       and the displacement map's detail. The colour terms weigh λ2 / max(λ1, λ2), the shape
       term λ1 / max(λ1, λ2) (so λ1 = 0.5 adds shape without diluting colour). The shape term
       counts only where it is informative and consistent: it is multiplied by
       ``Ss / (Ss + Sc)``, the share of the shape in the smaller structure-tensor eigenvalues
       of shape and colour about the pixel, and by a Lorentzian gate ``s² / (s² + r²)`` on
       its residual r (s twice the median residual), so where the surface itself changes
       (the lips protrude, the cavity opens) it neither pulls nor blurs. Smoothness: total
       variation (Charbonnier of the flow gradient) weighted by ``refine_alpha`` and
       weakened across texture edges by ``exp(-refine_edge |∇grey|)``; solved by red-black
       SOR; a 3 x 3 median of the field after each warp removes outliers (Sun et al. 2010).
       Below the matching levels the refinement continues on coarser levels (down to 16
       pixels), so large motions are found there. Without ``refine``, matching runs at
       every level (the paper's method).

    Shape is matched on its detail (D minus its Gaussian mean of ``window / 2`` pixels),
    and depth discontinuities (a gradient above 10x the map's median, and ``window / 2``
    pixels about it) are not used as shape features: a silhouette slides over the surface.
    Matches that fail the uniqueness test (SSD above 0.8 of the runner-up two pixels away) or
    disagree with the field of the others (over max(1 px, 3x the median deviation)) are
    dropped before G.

    Work starts at the finest pyramid level any stage uses: with the refinement, the maps are
    first reduced (2 x 2 means) to the finer of ``match_from`` and ``refine_from``, and that
    level's field is upsampled (bilinear) to full resolution at the end.

    Accuracy and speed, measured on the virtual rig (tests/test_flow.py, benches/bench_flow.py;
    CPU of one thread, machine shared):

    - 256 x 256 (refined at full resolution): mouth endpoint error 0.49 px on the test's pairs
      against 1.09 for OpenCV's best (DIS medium), 0.45x; about 140 ms of CPU.
      ``refine_iterations=8`` (the default before) gives 0.43 px for 1.25x the time.
    - 512 x 512 (refined at 256 x 256, matched at 128 x 128): about 140 ms of CPU, mean mouth
      error 0.77 px over 5 rig pairs against DeepFlow's 1.92 (the best peer's mean, 0.40x).
      On the easier pairs DIS medium is as good (benchmark pair: 0.96 against 0.90 px);
      ``refine_from=0, refine_iterations=8`` (full resolution) gives 0.46 px there for about
      5x the time.
    - The paper's configuration (``refine=False``) gives 2.6 px at 256. On the rig the shape
      adds little beside colour (``shape_weight=0`` is as accurate) and alone is weak: its
      detail is faint and changes where the mouth opens.

    Parameters
    ----------
    D_p, D_q : ndarray, float32, shape (H, W)
        Displacement maps in mm, NaN for no data.
    T_p, T_q : ndarray, float32, shape (H, W, 3), (H, W, 1) or (H, W)
        Textures (linear RGB in [0, 1]) or grey images. Matching uses the Rec. 709
        luminance; the refinement also the chroma of RGB textures.
    window : int
        Template side (the paper's n = m = 10), at every pyramid level.
    fraction : float
        Share of windows kept as features per modality and level, in (0, 1] (paper: 0.05).
    shape_weight : float
        λ1 in [0, 1]: 1 uses shape only, 0 colour only.
    search : int
        Search radius in pixels at each level, doubled at the coarsest (the reach at full
        resolution is about ``search * 2**levels``).
    levels : int or None
        Pyramid levels of the matching, including full resolution; None halves while four
        windows fit across, up to 5.
    sigma : float
        Standard deviation of G in pixels (of each level).
    consistency : bool
        Forward-backward check of the matches.
    refine : bool
        Variational refinement of the dense field (default on; off is the paper's method).
    refine_alpha : float
        Smoothness weight of the refinement (> 0).
    refine_iterations : int
        Warping iterations of the refinement per level (default 5; 8 before the speed work,
        for about 10 % less error at 1.25x the time).
    refine_gradient, refine_chroma : float
        Weights (>= 0) of the gradient-constancy and chroma terms, relative to the grey's.
    refine_edge : float
        How much texture edges weaken the smoothness (>= 0).
    match_from : int or None
        Finest pyramid level (0 = full resolution) of the sparse matching when refining; None:
        one level coarser than ``refine_from``.
    refine_from : int or None
        Finest pyramid level that is refined; finer ones take the upsampled field. None: the
        finest level of at most 2**17 pixels (256 x 256 maps are refined at full resolution,
        512 x 512 maps at 256 x 256).

    Returns
    -------
    ndarray, float32, shape (H, W, 2)
        F_pq, (dx, dy) in pixels, finite everywhere.

    Raises
    ------
    TypeError
        If an array is not float32.
    ValueError
        If shapes disagree, the window does not fit, an option is out of range, or a map is
        all NaN.

    Examples
    --------
    >>> import numpy as np
    >>> y, x = np.mgrid[0:64, 0:64].astype(np.float32)
    >>> tex = lambda s: (np.sin(0.4 * (x - s)) * np.cos(0.3 * y) + np.sin(0.9 * (x - s) - 0.7 * y)).astype(np.float32)
    >>> D = np.zeros((64, 64), np.float32)
    >>> F = hybrid_flow(D, tex(0.0), D, tex(2.0), shape_weight=0.0)
    >>> F.shape, round(float(np.median(F[..., 0])), 1)
    ((64, 64, 2), 2.0)
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction: must be in (0, 1], got {fraction}")
    if levels is not None and levels < 1:
        raise ValueError(f"levels: must be >= 1 (or None to choose), got {levels}")
    if refine_alpha <= 0 or refine_iterations < 0:
        raise ValueError("refine_alpha: must be > 0 and refine_iterations >= 0")
    for name, value in (("refine_gradient", refine_gradient), ("refine_chroma", refine_chroma), ("refine_edge", refine_edge)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: must be finite and >= 0, got {value}")
    for name, level in (("match_from", match_from), ("refine_from", refine_from)):
        if level is not None and level < 0:
            raise ValueError(f"{name}: must be >= 0, got {level}")
    return _core.hybrid_flow(
        D_p,
        _texture("T_p", T_p),
        D_q,
        _texture("T_q", T_q),
        window=int(window),
        fraction=float(fraction),
        shape_weight=float(shape_weight),
        search=int(search),
        levels=0 if levels is None else int(levels),
        sigma=float(sigma),
        consistency=bool(consistency),
        refine=bool(refine),
        refine_alpha=float(refine_alpha),
        refine_iterations=int(refine_iterations),
        refine_gradient=float(refine_gradient),
        refine_chroma=float(refine_chroma),
        refine_edge=float(refine_edge),
        match_from=None if match_from is None else int(match_from),
        refine_from=None if refine_from is None else int(refine_from),
    )
