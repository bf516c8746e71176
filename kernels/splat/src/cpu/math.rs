//! Small fixed-size linear algebra used by the CPU kernels (row-major 3x3, f32).

pub type V3 = [f32; 3];
pub type M3 = [[f32; 3]; 3];

#[inline]
pub fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub fn mv(m: &M3, v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `mᵀ v`.
#[inline]
pub fn mtv(m: &M3, v: V3) -> V3 {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

#[inline]
pub fn mm(a: &M3, b: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}

#[inline]
pub fn transpose(a: &M3) -> M3 {
    [
        [a[0][0], a[1][0], a[2][0]],
        [a[0][1], a[1][1], a[2][1]],
        [a[0][2], a[1][2], a[2][2]],
    ]
}

/// Outer product `a bᵀ`.
#[inline]
pub fn outer(a: V3, b: V3) -> M3 {
    [
        [a[0] * b[0], a[0] * b[1], a[0] * b[2]],
        [a[1] * b[0], a[1] * b[1], a[1] * b[2]],
        [a[2] * b[0], a[2] * b[1], a[2] * b[2]],
    ]
}

#[inline]
pub fn add_m(a: &mut M3, b: &M3) {
    for i in 0..3 {
        for j in 0..3 {
            a[i][j] += b[i][j];
        }
    }
}

/// Normalised quaternion (wxyz) and its norm; identity for a zero or non-finite input.
#[inline]
pub fn quat_normalize(q: [f32; 4]) -> ([f32; 4], f32) {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 1e-12 && n.is_finite() {
        ([q[0] / n, q[1] / n, q[2] / n, q[3] / n], n)
    } else {
        ([1.0, 0.0, 0.0, 0.0], 0.0)
    }
}

/// Rotation matrix of a unit quaternion (wxyz).
#[inline]
pub fn quat_to_rot(q: [f32; 4]) -> M3 {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Gradient w.r.t. the unit quaternion (wxyz) given dL/dR.
#[inline]
pub fn quat_to_rot_backward(q: [f32; 4], g: &M3) -> [f32; 4] {
    let [w, x, y, z] = q;
    [
        2.0 * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]),
        2.0 * (y * g[0][1] + z * g[0][2] + y * g[1][0] - 2.0 * x * g[1][1] - w * g[1][2]
            + z * g[2][0]
            + w * g[2][1]
            - 2.0 * x * g[2][2]),
        2.0 * (-2.0 * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2]
            - w * g[2][0]
            + z * g[2][1]
            - 2.0 * y * g[2][2]),
        2.0 * (-2.0 * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - 2.0 * z * g[1][1]
            + y * g[1][2]
            + x * g[2][0]
            + y * g[2][1]),
    ]
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `e^x` for the per-pixel Gaussian weights of both CPU passes: Cephes' `expf` (Cody-Waite
/// reduction by ln 2, degree-5 polynomial, scaling by 2^n through the exponent bits). Branch-free,
/// so the loops over a tile row vectorise; within 2 ulp of `e^x` on [-87, 88] (tested against
/// f64). The input is clamped to [-87, 88] (NaN maps into that range): below, the weight is
/// e^-87 ~ 1.6e-38, far under any alpha threshold.
#[inline(always)]
#[allow(clippy::excessive_precision, clippy::manual_clamp)]
pub fn exp_fast(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.max(-87.0).min(88.0);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let ni = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let r = x - n * 0.693_359_375 - n * -2.121_944_40e-4;
    let z = r * r;
    let p = ((((1.987_569_150_0e-4 * r + 1.398_199_950_7e-3) * r + 8.333_451_907_3e-3) * r
        + 4.166_579_589_4e-2)
        * r
        + 1.666_666_545_9e-1)
        * r
        + 5.000_000_120_1e-1;
    let e = p * z + r + 1.0;
    e * f32::from_bits(((ni + 127) as u32) << 23)
}

/// `x.floor()` without a libm call (x86_64 without SSE4.1 has no rounding instruction); equal to
/// it except that it may return `+0.0` for `-0.0`, which the callers (pixel bounds cast to
/// integers) do not distinguish.
#[inline(always)]
pub(crate) fn floor_f32(x: f32) -> f32 {
    if x.abs() < 8_388_608.0 {
        let t = x as i32 as f32;
        if t > x { t - 1.0 } else { t }
    } else {
        x
    }
}

/// `x.ceil()` without a libm call, as [`floor_f32`] (may return `+0.0` for `-0.0` and for
/// `(-1, 0)`).
#[inline(always)]
pub(crate) fn ceil_f32(x: f32) -> f32 {
    if x.abs() < 8_388_608.0 {
        let t = x as i32 as f32;
        if t < x { t + 1.0 } else { t }
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::{ceil_f32, exp_fast, floor_f32};

    /// The inline roundings equal libm's up to the sign of zero, including NaN, infinities,
    /// halves, huge values and the edges of the exact-integer range.
    #[test]
    fn inline_floor_ceil_match_libm() {
        let mut xs: Vec<f64> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            1.5,
            -1.5,
            2.0f64.powi(52) - 0.5,
            -(2.0f64.powi(52) - 0.5),
            2.0f64.powi(52),
            2.0f64.powi(53) + 2.0,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
        ];
        let mut v = -70.3f64;
        while v < 70.0 {
            xs.push(v);
            v += 0.173;
        }
        for &x in &xs {
            let xf = x as f32;
            let samef = |a: f32, b: f32| (a.is_nan() && b.is_nan()) || a == b;
            assert!(samef(floor_f32(xf), xf.floor()), "floorf {xf}");
            assert!(samef(ceil_f32(xf), xf.ceil()), "ceilf {xf}");
        }
        for xf in [8_388_607.5f32, -8_388_607.5, 8_388_608.0, 1e20, -1e20] {
            assert_eq!(floor_f32(xf), xf.floor());
            assert_eq!(ceil_f32(xf), xf.ceil());
        }
    }

    #[test]
    fn exp_fast_is_within_2_ulp() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let e = exp_fast(x) as f64;
            let t = (x as f64).exp();
            let ulp = (t as f32).to_bits();
            let ulp = (f32::from_bits(ulp + 1) - f32::from_bits(ulp)) as f64;
            worst = worst.max((e - t).abs() / ulp);
            x += 0.000_731;
        }
        assert!(worst <= 2.0, "exp_fast off by {worst} ulp");
        assert_eq!(exp_fast(0.0), 1.0);
        assert!(exp_fast(-1e30) > 0.0 && exp_fast(-1e30) < 1e-37);
        assert!(exp_fast(f32::NAN).is_finite());
    }
}
