"""WGS84 <-> UTM (Transverse Mercator, Krueger series to order n^6; Karney 2011), numpy only.

nuPlan's map reader reprojects every GeoPackage layer to the CRS named in `meta.projectedCoordSystem`
(`gdf.to_crs(...)`, PROJ). Layers stored in EPSG:4326 (lon, lat) are converted here with the same
series PROJ's `tmerc` / `etmerc` uses (sub-millimetre agreement within a UTM zone); layers already in
the target CRS are returned unchanged.
"""

from __future__ import annotations

import numpy as np

A_WGS84 = 6378137.0
F_WGS84 = 1.0 / 298.257223563
K0 = 0.9996

_n = F_WGS84 / (2.0 - F_WGS84)
_e = np.sqrt(F_WGS84 * (2.0 - F_WGS84))
_A = A_WGS84 / (1.0 + _n) * (1.0 + _n**2 / 4.0 + _n**4 / 64.0 + _n**6 / 256.0)
_ALPHA = np.array([
    _n / 2 - 2 * _n**2 / 3 + 5 * _n**3 / 16 + 41 * _n**4 / 180 - 127 * _n**5 / 288 + 7891 * _n**6 / 37800,
    13 * _n**2 / 48 - 3 * _n**3 / 5 + 557 * _n**4 / 1440 + 281 * _n**5 / 630 - 1983433 * _n**6 / 1935360,
    61 * _n**3 / 240 - 103 * _n**4 / 140 + 15061 * _n**5 / 26880 + 167603 * _n**6 / 181440,
    49561 * _n**4 / 161280 - 179 * _n**5 / 168 + 6601661 * _n**6 / 7257600,
    34729 * _n**5 / 80640 - 3418889 * _n**6 / 1995840,
    212378941 * _n**6 / 319334400,
])  # fmt: skip
_BETA = np.array([
    _n / 2 - 2 * _n**2 / 3 + 37 * _n**3 / 96 - _n**4 / 360 - 81 * _n**5 / 512 + 96199 * _n**6 / 604800,
    _n**2 / 48 + _n**3 / 15 - 437 * _n**4 / 1440 + 46 * _n**5 / 105 - 1118711 * _n**6 / 3870720,
    17 * _n**3 / 480 - 37 * _n**4 / 840 - 209 * _n**5 / 4480 + 5569 * _n**6 / 90720,
    4397 * _n**4 / 161280 - 11 * _n**5 / 504 - 830251 * _n**6 / 7257600,
    4583 * _n**5 / 161280 - 108847 * _n**6 / 3991680,
    20648693 * _n**6 / 638668800,
])  # fmt: skip
_J = np.arange(1, 7)


def utm_zone(epsg: int) -> tuple[int, bool]:
    """EPSG:326zz (north) / 327zz (south) -> (zone, north). Raises ValueError otherwise."""
    if epsg // 100 not in (326, 327) or not 1 <= epsg % 100 <= 60:
        raise ValueError(f"EPSG:{epsg} is not a WGS84 / UTM zone (expected 32601..32660 or 32701..32760)")
    return epsg % 100, epsg // 100 == 326


def lonlat_to_utm(lonlat, epsg: int) -> np.ndarray:
    """[..., 2] (lon, lat) degrees -> [..., 2] (easting, northing) metres in UTM EPSG:326zz / 327zz."""
    zone, north = utm_zone(epsg)
    ll = np.asarray(lonlat, dtype=np.float64)
    lam = np.radians(ll[..., 0] - (6.0 * zone - 183.0))
    phi = np.radians(ll[..., 1])
    sphi = np.sin(phi)
    t = np.sinh(np.arctanh(sphi) - _e * np.arctanh(_e * sphi))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arctanh(np.sin(lam) / np.sqrt(1.0 + t * t))
    j2 = 2.0 * _J
    xi = xi_p + np.sum(_ALPHA * np.sin(j2 * xi_p[..., None]) * np.cosh(j2 * eta_p[..., None]), axis=-1)
    eta = eta_p + np.sum(_ALPHA * np.cos(j2 * xi_p[..., None]) * np.sinh(j2 * eta_p[..., None]), axis=-1)
    e = 500000.0 + K0 * _A * eta
    nn = K0 * _A * xi + (0.0 if north else 10000000.0)
    return np.stack([e, nn], axis=-1)


def utm_to_lonlat(en, epsg: int) -> np.ndarray:
    """Inverse of `lonlat_to_utm`: [..., 2] (easting, northing) -> [..., 2] (lon, lat) degrees."""
    zone, north = utm_zone(epsg)
    en = np.asarray(en, dtype=np.float64)
    xi = (en[..., 1] - (0.0 if north else 10000000.0)) / (K0 * _A)
    eta = (en[..., 0] - 500000.0) / (K0 * _A)
    j2 = 2.0 * _J
    xi_p = xi - np.sum(_BETA * np.sin(j2 * xi[..., None]) * np.cosh(j2 * eta[..., None]), axis=-1)
    eta_p = eta - np.sum(_BETA * np.cos(j2 * xi[..., None]) * np.sinh(j2 * eta[..., None]), axis=-1)
    tau_p = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    tau = tau_p.copy()
    e2 = _e * _e
    for _ in range(6):  # Newton on tau' (tau) = tau_p
        s = np.sinh(_e * np.arctanh(_e * tau / np.sqrt(1.0 + tau * tau)))
        tp = tau * np.sqrt(1.0 + s * s) - s * np.sqrt(1.0 + tau * tau)
        d = (1.0 - e2) * np.sqrt(1.0 + tp * tp) * np.sqrt(1.0 + tau * tau) / (1.0 + (1.0 - e2) * tau * tau)
        tau = tau + (tau_p - tp) / d
    lon = np.degrees(lam) + (6.0 * zone - 183.0)
    lat = np.degrees(np.arctan(tau))
    return np.stack([lon, lat], axis=-1)
