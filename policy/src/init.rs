//! Orthogonal initialisation (Saxe et al.; as `torch.nn.init.orthogonal_`), from our seeded [`Rng`].
//!
//! A Gaussian matrix of the weight's shape is orthonormalised by Gram–Schmidt along its longer
//! side (in f64), its sign fixed so the result is unique for a given Gaussian draw, and scaled
//! by the gain. Rows are orthonormal when `out ≤ in`, columns otherwise.

use tpsp_sim::rng::Rng;

/// An `[rows, cols]` row-major orthogonal matrix scaled by `gain`.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut Rng) -> Vec<f32> {
    // Orthonormalise the k = min(rows, cols) vectors of length n = max(rows, cols).
    let (k, n) = (rows.min(cols), rows.max(cols));
    let mut q: Vec<Vec<f64>> = (0..k).map(|_| (0..n).map(|_| rng.normal()).collect()).collect();
    for i in 0..k {
        // Modified Gram–Schmidt, twice for numerical safety.
        for _ in 0..2 {
            for j in 0..i {
                let dot: f64 = q[i].iter().zip(&q[j]).map(|(a, b)| a * b).sum();
                let qj = q[j].clone();
                q[i].iter_mut().zip(&qj).for_each(|(a, b)| *a -= dot * b);
            }
        }
        let norm = q[i].iter().map(|a| a * a).sum::<f64>().sqrt();
        // A Gaussian vector in the span of the previous ones has probability zero.
        let norm = if norm > 1e-12 { norm } else { 1.0 };
        q[i].iter_mut().for_each(|a| *a /= norm);
    }
    let mut out = vec![0f32; rows * cols];
    for (i, v) in q.iter().enumerate() {
        for (j, &x) in v.iter().enumerate() {
            // Vectors are rows when rows ≤ cols, columns otherwise.
            let (r, c) = if rows <= cols { (i, j) } else { (j, i) };
            out[r * cols + c] = (gain * x) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gram(m: &[f32], rows: usize, cols: usize, by_rows: bool) -> Vec<f64> {
        let k = if by_rows { rows } else { cols };
        let at = |v: usize, i: usize| if by_rows { m[v * cols + i] } else { m[i * cols + v] } as f64;
        let n = if by_rows { cols } else { rows };
        let mut g = vec![0.0; k * k];
        for a in 0..k {
            for b in 0..k {
                g[a * k + b] = (0..n).map(|i| at(a, i) * at(b, i)).sum();
            }
        }
        g
    }

    #[test]
    fn is_orthogonal_with_gain() {
        for &(rows, cols) in &[(64, 13), (13, 64), (64, 64), (91, 64), (1, 64)] {
            let gain = 2f64.sqrt();
            let m = orthogonal(rows, cols, gain, &mut Rng::new(5));
            let by_rows = rows <= cols;
            let k = rows.min(cols);
            let g = gram(&m, rows, cols, by_rows);
            for a in 0..k {
                for b in 0..k {
                    let want = if a == b { 2.0 } else { 0.0 };
                    assert!((g[a * k + b] - want).abs() < 1e-4, "{rows}x{cols} G[{a},{b}] = {}", g[a * k + b]);
                }
            }
        }
        assert_eq!(orthogonal(8, 3, 1.0, &mut Rng::new(1)), orthogonal(8, 3, 1.0, &mut Rng::new(1)));
        assert_ne!(orthogonal(8, 3, 1.0, &mut Rng::new(1)), orthogonal(8, 3, 1.0, &mut Rng::new(2)));
    }
}
