//! Test helpers shared by the integration tests (included with `mod common;`).
#![allow(dead_code)]

/// SplitMix64: a tiny deterministic generator (no dev-dependency needed).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    pub fn bool(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
}

/// A mask with a rectangular hole, a separate island and a single isolated cell.
pub fn holey_mask(gy: usize, gx: usize) -> Vec<bool> {
    let mut m = vec![true; gy * gx];
    for iy in 0..gy {
        for ix in 0..gx {
            let k = iy * gx + ix;
            // Hole in the middle.
            if iy >= gy / 3 && iy < gy / 2 && ix >= gx / 3 && ix < gx / 2 {
                m[k] = false;
            }
            // A vertical wall cutting off the right-hand part (disconnected component).
            if ix == gx - 4 {
                m[k] = false;
            }
        }
    }
    // An isolated single cell at (0, gx - 2): clear its neighbours.
    let k = gx - 2;
    m[k] = true;
    m[k - 1] = false;
    m[k + 1] = false;
    m[k + gx] = false;
    m
}

pub fn random_mask(rng: &mut Rng, n: usize, p: f64) -> Vec<bool> {
    let mut m: Vec<bool> = (0..n).map(|_| rng.bool(p)).collect();
    m[rng.below(n)] = true;
    m
}
