//! Exact ray tests against tree and rock shapes (same shapes and conventions as the world's
//! collision geometry; NED frame, elevations up-positive).

use nalgebra::Vector3;

/// Smallest root >= 0 of `a t^2 + b t + c` that is an entry (or the exit when starting inside).
#[inline(always)]
fn quad_roots(a: f64, b: f64, c: f64) -> Option<(f64, f64)> {
    if a.abs() < 1e-14 {
        return None;
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let r1 = (-b - sq) / (2.0 * a);
    let r2 = (-b + sq) / (2.0 * a);
    Some(if r1 < r2 { (r1, r2) } else { (r2, r1) })
}

/// Ray vs vertical cylinder (axis at `cx, cy`, radius `r`, elevations `[u_lo, u_hi]`), no caps.
/// Returns `(t, normal_ned)` for the first hit in `[0, t_max]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn ray_cylinder(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    cx: f64,
    cy: f64,
    r: f64,
    u_lo: f64,
    u_hi: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>)> {
    let px = o.x - cx;
    let py = o.y - cy;
    let a = d.x * d.x + d.y * d.y;
    let b = 2.0 * (px * d.x + py * d.y);
    let c = px * px + py * py - r * r;
    let (t0, t1) = quad_roots(a, b, c)?;
    for t in [t0, t1] {
        if t < 0.0 || t > t_max {
            continue;
        }
        let u = -(o.z + d.z * t);
        if u >= u_lo && u <= u_hi {
            let nx = (px + d.x * t) / r;
            let ny = (py + d.y * t) / r;
            let n = if t == t0 {
                Vector3::new(nx, ny, 0.0)
            } else {
                Vector3::new(-nx, -ny, 0.0)
            };
            return Some((t, n));
        }
    }
    None
}

/// Ray vs vertical-axis ellipsoid (centre `cx, cy, cu` with elevation `cu`, horizontal semi-axis
/// `rh`, vertical semi-axis `rv`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn ray_ellipsoid(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    cx: f64,
    cy: f64,
    cu: f64,
    rh: f64,
    rv: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>)> {
    let k = rh / rv;
    let px = o.x - cx;
    let py = o.y - cy;
    let pu = (-o.z - cu) * k;
    let du = -d.z * k;
    let a = d.x * d.x + d.y * d.y + du * du;
    let b = 2.0 * (px * d.x + py * d.y + pu * du);
    let c = px * px + py * py + pu * pu - rh * rh;
    let (t0, t1) = quad_roots(a, b, c)?;
    let t = if t0 >= 0.0 {
        t0
    } else if t1 >= 0.0 {
        0.0
    } else {
        return None;
    };
    if t > t_max {
        return None;
    }
    let hx = px + d.x * t;
    let hy = py + d.y * t;
    let hu = (pu + du * t) / k; // elevation offset from the centre
    let n = Vector3::new(hx / (rh * rh), hy / (rh * rh), -hu / (rv * rv)).normalize();
    Some((t, n))
}

/// Ray vs solid vertical cone: apex at elevation `u_apex`, base disc of radius `r` at `u_base`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn ray_cone(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    cx: f64,
    cy: f64,
    u_base: f64,
    u_apex: f64,
    r: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>)> {
    let hgt = u_apex - u_base;
    let k = r / hgt;
    let k2 = k * k;
    let px = o.x - cx;
    let py = o.y - cy;
    let w0 = u_apex + o.z; // apex elevation minus origin elevation
    let du = -d.z;
    // Origin inside the cone: report contact at t = 0.
    if w0 >= 0.0 && w0 <= hgt && px * px + py * py <= k2 * w0 * w0 {
        return Some((0.0, Vector3::new(0.0, 0.0, -1.0)));
    }
    let mut best: Option<(f64, Vector3<f64>)> = None;
    let a = d.x * d.x + d.y * d.y - k2 * du * du;
    let b = 2.0 * (px * d.x + py * d.y + k2 * w0 * du);
    let c = px * px + py * py - k2 * w0 * w0;
    if let Some((t0, t1)) = quad_roots(a, b, c) {
        for t in [t0, t1] {
            if t < 0.0 || t > t_max {
                continue;
            }
            let w = w0 - du * t;
            if w >= 0.0 && w <= hgt {
                let hx = px + d.x * t;
                let hy = py + d.y * t;
                let n = Vector3::new(hx, hy, -k2 * w).normalize();
                best = Some((t, n));
                break;
            }
        }
    }
    // Base cap, seen from below.
    if du > 1e-12 {
        let t = (u_base + o.z) / du;
        if t >= 0.0 && t <= t_max && best.is_none_or(|(bt, _)| t < bt) {
            let hx = px + d.x * t;
            let hy = py + d.y * t;
            if hx * hx + hy * hy <= r * r {
                best = Some((t, Vector3::new(0.0, 0.0, 1.0)));
            }
        }
    }
    best
}

/// Ray vs sphere; `(t, normal_ned)`, t = 0 when the origin is inside.
#[inline(always)]
pub(super) fn ray_sphere(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    c: &Vector3<f64>,
    r: f64,
    t_max: f64,
) -> Option<(f64, Vector3<f64>)> {
    let p = o - c;
    let a = d.norm_squared();
    let b = 2.0 * p.dot(d);
    let cc = p.norm_squared() - r * r;
    let (t0, t1) = quad_roots(a, b, cc)?;
    let t = if t0 >= 0.0 {
        t0
    } else if t1 >= 0.0 {
        0.0
    } else {
        return None;
    };
    if t > t_max {
        return None;
    }
    Some((t, (p + d * t) / r))
}
