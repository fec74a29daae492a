"""Argument checking shared by the public constructors.

Each helper turns user input into a float array of a known shape, or raises a typed
error from :mod:`slmpc.errors` that names the argument.
"""

from __future__ import annotations

import functools
import inspect
import numbers

import numpy as np

from .errors import ArgumentTypeError, NonFiniteStateError, ParameterError, ShapeError, unknown_keyword


def checked_keywords(fn):
    """Give a public function or constructor typed errors for a call that does not bind.

    An unknown keyword raises :class:`~slmpc.errors.UnknownKeywordError` naming the
    closest valid keyword (checked before the call; functions taking ``**kwargs``
    check their own); a missing or surplus argument raises
    :class:`~slmpc.errors.ArgumentTypeError` with Python's message. Errors raised
    inside ``fn`` pass unchanged. The wrapper keeps ``fn``'s signature
    (``inspect.signature`` follows ``__wrapped__``) and costs a set lookup per keyword.
    """
    params = inspect.signature(fn).parameters
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    valid = frozenset(k for k, p in params.items() if p.kind in kinds and k not in ("self", "cls"))
    open_keywords = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    owner = fn.__qualname__
    label = owner[: -len(".__init__")] if owner.endswith(".__init__") else fn.__name__

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not open_keywords:
            for key in kwargs:
                if key not in valid:
                    raise unknown_keyword(label, key, valid)
        try:
            return fn(*args, **kwargs)
        except TypeError as exc:
            # raised while binding the call (no frame of fn below this one): a bad call
            if exc.__traceback__ is not None and exc.__traceback__.tb_next is None \
                    and not isinstance(exc, ArgumentTypeError):
                raise ArgumentTypeError(str(exc)) from None
            raise

    return wrapper


def as_seed(value, name: str = "seed"):
    """A random seed: ``None`` or an integer ``>= 0`` (bools are rejected)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ArgumentTypeError(f"{name} must be None or an integer >= 0, got {type(value).__name__} {value!r}")
    if value < 0:
        raise ParameterError(f"{name} must be None or an integer >= 0, got {value}")
    return int(value)


def as_array(value, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Convert ``value`` to a float array, checking its shape and finiteness."""
    if type(value) is np.ndarray and value.dtype == np.float64 and (shape is None or value.shape == shape) \
            and np.isfinite(value).all():  # every control step's case, without np.array's conversion
        return value.copy()
    if isinstance(value, (str, bytes)) or value is None:
        raise ArgumentTypeError(f"{name} must be an array of numbers, got {type(value).__name__}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ArgumentTypeError(
            f"{name} must be an array of numbers, got {type(value).__name__} ({exc})"
        ) from None
    if shape is not None and arr.shape != tuple(shape):
        raise ShapeError(f"{name} has shape {arr.shape}, expected {tuple(shape)}")
    if not np.isfinite(arr).all():  # the method: np.all's dispatch costs as much as the test
        raise ParameterError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def as_state(x, name: str, nx: int) -> np.ndarray:
    """A measured state: shape ``(nx,)``; NaN/inf raise :class:`NonFiniteStateError`."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (nx,) and np.isfinite(x).all():
        return x.copy()  # every control step's case, without np.array's conversion
    if isinstance(x, (str, bytes)) or x is None:
        raise ArgumentTypeError(f"{name} must be an array of numbers, got {type(x).__name__}")
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{name} must be an array of numbers, got {type(x).__name__}") from None
    if arr.shape != (nx,):
        raise ShapeError(f"{name} has shape {arr.shape}, expected ({nx},) for a state of dimension {nx}")
    if not np.isfinite(arr).all():
        raise NonFiniteStateError(f"{name} holds non-finite values: {arr.tolist()}")
    return arr


def per_joint(value, name: str, n: int, *, default=None, positive=False, nonnegative=False) -> np.ndarray:
    """A per-joint parameter: a scalar (broadcast) or a sequence of length ``n``."""
    if value is None:
        if default is None:
            raise ParameterError(f"{name} is required (a number or {n} numbers)")
        value = default
    if isinstance(value, bool):
        raise ArgumentTypeError(f"{name} must be a number or a sequence of {n} numbers, got bool")
    if isinstance(value, numbers.Number):
        arr = np.full(n, float(value))
    else:
        arr = as_array(value, name)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        elif arr.shape != (n,):
            raise ShapeError(f"{name} has shape {arr.shape}, expected ({n},): one value per link/joint")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ParameterError(f"{name} must be > 0 for every joint, got {arr.tolist()}")
    if nonnegative and np.any(arr < 0):
        raise ParameterError(f"{name} must be >= 0 for every joint, got {arr.tolist()}")
    return arr


def weight_matrix(value, name: str, dim: int, *, what: str, definite: str = "positive") -> np.ndarray:
    """A cost weight: scalar, diagonal vector of length ``dim`` or ``(dim, dim)`` matrix.

    ``definite`` is ``"positive"`` (Q_f, R) or ``"semi"`` (Q); the matrix must be
    symmetric.
    """
    if isinstance(value, bool):
        raise ArgumentTypeError(f"{name} must be a number, a vector or a matrix, got bool")
    if isinstance(value, numbers.Number) or np.ndim(value) == 0:
        scalar = as_array(value, name)  # finite (inf * eye would put NaN off the diagonal)
        mat = float(scalar) * np.eye(dim)
    else:
        arr = as_array(value, name)
        if arr.ndim == 0:
            mat = float(arr) * np.eye(dim)
        elif arr.shape == (dim,):
            mat = np.diag(arr)
        elif arr.shape == (dim, dim):
            mat = arr
        else:
            raise ShapeError(
                f"{name} has shape {arr.shape}, expected ({dim},) or ({dim}, {dim}) for {what} of dimension {dim}"
            )
    if not np.all(np.isfinite(mat)):
        raise ParameterError(f"{name} must be finite, got {np.asarray(value, dtype=float).tolist()}")
    if not np.allclose(mat, mat.T, atol=1e-12, rtol=1e-9):
        raise ParameterError(f"{name} must be symmetric, got one with max |{name} - {name}^T| = "
                             f"{np.abs(mat - mat.T).max():.3g}")
    eig = np.linalg.eigvalsh(0.5 * (mat + mat.T))
    if definite == "positive" and eig.min() <= 0:
        raise ParameterError(f"{name} must be positive definite, its smallest eigenvalue is {eig.min():.3g}")
    if definite == "semi" and eig.min() < -1e-12 * max(1.0, abs(eig.max())):
        raise ParameterError(
            f"{name} must be positive semi-definite, its smallest eigenvalue is {eig.min():.3g}"
        )
    return 0.5 * (mat + mat.T)


def positive_int(value, name: str, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (bools are rejected)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ArgumentTypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    value = int(value)
    if value < minimum:
        raise ParameterError(f"{name} must be >= {minimum}, got {value}")
    return value


def positive_float(value, name: str, *, allow_zero: bool = False) -> float:
    """A finite float ``> 0`` (or ``>= 0`` with ``allow_zero``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be a finite number {bound}, got {value}")
    return value


def bounds_pair(u_min, u_max, nu: int, names=("u_min", "u_max")) -> tuple[np.ndarray, np.ndarray]:
    """Input bounds: scalars or length-``nu`` vectors (``+-inf`` allowed), ``u_min <= u_max``."""
    lo = _bound(u_min, names[0], nu, -np.inf)
    hi = _bound(u_max, names[1], nu, np.inf)
    # a lower bound of +inf (upper of -inf) admits no finite input at all
    for arr, label, bad in ((lo, names[0], np.inf), (hi, names[1], -np.inf)):
        if np.any(arr == bad):
            raise ParameterError(f"{label} must be a finite number or {-bad}, got {arr.tolist()}")
    if np.any(lo > hi):
        bad = int(np.argmax(lo > hi))
        raise ParameterError(
            f"{names[0]} must be <= {names[1]} elementwise; at index {bad} "
            f"{names[0]}={lo[bad]} > {names[1]}={hi[bad]}"
        )
    return lo, hi


def _bound(value, name: str, nu: int, default: float) -> np.ndarray:
    if value is None:
        return np.full(nu, default)
    if isinstance(value, (str, bytes, bool)):
        raise ArgumentTypeError(f"{name} must be a number or {nu} numbers, got {type(value).__name__}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{name} must be a number or {nu} numbers, got {type(value).__name__}") from None
    if arr.ndim == 0:
        arr = np.full(nu, float(arr))
    if arr.shape != (nu,):
        raise ShapeError(f"{name} has shape {arr.shape}, expected ({nu},): one bound per input")
    if np.any(np.isnan(arr)):
        raise ParameterError(f"{name} must not hold NaN, got {arr.tolist()}")
    return arr
