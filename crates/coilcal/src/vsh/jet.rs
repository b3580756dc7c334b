//! Truncated Taylor jets of polynomials in (x, y, z): the value with its gradient ([`Jet1`]) and also its
//! Hessian ([`Jet2`]). Running the solid-harmonic recurrences on jets differentiates them exactly, with
//! no division by r or sin θ anywhere, so the results are exact at the origin and on the z-axis.
//!
//! Products follow Leibniz: ∇(ab) = a∇b + b∇a and ∂ᵢ∂ⱼ(ab) = a∂ᵢ∂ⱼb + b∂ᵢ∂ⱼa + ∂ᵢa∂ⱼb + ∂ⱼa∂ᵢb.

/// Operations the recurrences need; implemented by [`Jet1`] and [`Jet2`].
pub(crate) trait Jet: Copy {
    /// The constant c.
    fn constant(c: f64) -> Self;
    /// The coordinate functions x, y, z and r² = x² + y² + z² at the point `p`.
    fn coordinates(p: [f64; 3]) -> [Self; 4];
    /// The product of two jets.
    fn mul(self, other: Self) -> Self;
    /// `self · a + other · b` for scalars a and b.
    fn lincomb(self, a: f64, other: Self, b: f64) -> Self;
    /// `self · a`.
    fn scale(self, a: f64) -> Self;
}

/// Value and gradient: `[f, ∂x f, ∂y f, ∂z f]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Jet1(pub [f64; 4]);

/// Value, gradient and Hessian (upper triangle `xx xy xz yy yz zz`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Jet2 {
    pub v: f64,
    pub g: [f64; 3],
    pub h: [f64; 6],
}

/// Index pairs (i, j) of the stored Hessian entries.
pub(crate) const HESSIAN_PAIRS: [(usize, usize); 6] =
    [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

impl Jet for Jet1 {
    #[inline(always)]
    fn constant(c: f64) -> Self {
        Jet1([c, 0.0, 0.0, 0.0])
    }
    #[inline(always)]
    fn coordinates(p: [f64; 3]) -> [Self; 4] {
        let [x, y, z] = p;
        [
            Jet1([x, 1.0, 0.0, 0.0]),
            Jet1([y, 0.0, 1.0, 0.0]),
            Jet1([z, 0.0, 0.0, 1.0]),
            Jet1([x * x + y * y + z * z, 2.0 * x, 2.0 * y, 2.0 * z]),
        ]
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        let (a, b) = (self.0, o.0);
        Jet1([
            a[0] * b[0],
            a[0] * b[1] + a[1] * b[0],
            a[0] * b[2] + a[2] * b[0],
            a[0] * b[3] + a[3] * b[0],
        ])
    }
    #[inline(always)]
    fn lincomb(self, a: f64, o: Self, b: f64) -> Self {
        let (p, q) = (self.0, o.0);
        Jet1([
            p[0] * a + q[0] * b,
            p[1] * a + q[1] * b,
            p[2] * a + q[2] * b,
            p[3] * a + q[3] * b,
        ])
    }
    #[inline(always)]
    fn scale(self, a: f64) -> Self {
        let p = self.0;
        Jet1([p[0] * a, p[1] * a, p[2] * a, p[3] * a])
    }
}

impl Jet for Jet2 {
    #[inline(always)]
    fn constant(c: f64) -> Self {
        Jet2 {
            v: c,
            g: [0.0; 3],
            h: [0.0; 6],
        }
    }
    #[inline(always)]
    fn coordinates(p: [f64; 3]) -> [Self; 4] {
        let [x, y, z] = p;
        let lin = |v: f64, i: usize| {
            let mut g = [0.0; 3];
            g[i] = 1.0;
            Jet2 { v, g, h: [0.0; 6] }
        };
        [
            lin(x, 0),
            lin(y, 1),
            lin(z, 2),
            Jet2 {
                v: x * x + y * y + z * z,
                g: [2.0 * x, 2.0 * y, 2.0 * z],
                h: [2.0, 0.0, 0.0, 2.0, 0.0, 2.0],
            },
        ]
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        let g = [
            self.v * o.g[0] + o.v * self.g[0],
            self.v * o.g[1] + o.v * self.g[1],
            self.v * o.g[2] + o.v * self.g[2],
        ];
        let mut h = [0.0; 6];
        for (n, &(i, j)) in HESSIAN_PAIRS.iter().enumerate() {
            h[n] = self.v * o.h[n] + o.v * self.h[n] + self.g[i] * o.g[j] + self.g[j] * o.g[i];
        }
        Jet2 {
            v: self.v * o.v,
            g,
            h,
        }
    }
    #[inline(always)]
    fn lincomb(self, a: f64, o: Self, b: f64) -> Self {
        let h = std::array::from_fn(|n| self.h[n] * a + o.h[n] * b);
        Jet2 {
            v: self.v * a + o.v * b,
            g: [
                self.g[0] * a + o.g[0] * b,
                self.g[1] * a + o.g[1] * b,
                self.g[2] * a + o.g[2] * b,
            ],
            h,
        }
    }
    #[inline(always)]
    fn scale(self, a: f64) -> Self {
        self.lincomb(a, self, 0.0)
    }
}
