//! Domain-gap figures between two sets of embeddings (e.g. renders and real photos):
//! Fréchet distance of Gaussian fits, kernel inception-style distance (unbiased MMD² with
//! the cubic polynomial kernel), and a domain classifier's held-out accuracy with the
//! proxy A-distance derived from it.

use serde::{Deserialize, Serialize};

/// The three figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GapFigures {
    /// ‖μ₁ − μ₂‖² + Tr(Σ₁ + Σ₂ − 2(Σ₁Σ₂)^½).
    pub frechet: f64,
    /// Unbiased MMD² with k(x, y) = (xᵀy / d + 1)³.
    pub kid: f64,
    /// Held-out accuracy of a logistic-regression domain classifier (0.5: no gap).
    pub domain_accuracy: f64,
    /// 2 (1 − 2ε) with ε the classifier's held-out error, clipped at 0.
    pub proxy_a_distance: f64,
}

type Matrix = Vec<Vec<f64>>;

// Index loops read as the matrix formulas they implement.
#[allow(clippy::needless_range_loop)]
fn mean_cov(x: &[Vec<f32>]) -> (Vec<f64>, Matrix) {
    let (n, d) = (x.len(), x.first().map_or(0, Vec::len));
    let mut mu = vec![0f64; d];
    for v in x {
        for (m, a) in mu.iter_mut().zip(v) {
            *m += f64::from(*a) / n as f64;
        }
    }
    let mut cov = vec![vec![0f64; d]; d];
    for v in x {
        for i in 0..d {
            let a = f64::from(v[i]) - mu[i];
            for j in i..d {
                cov[i][j] += a * (f64::from(v[j]) - mu[j]) / (n.max(2) - 1) as f64;
            }
        }
    }
    for i in 0..d {
        for j in 0..i {
            cov[i][j] = cov[j][i];
        }
    }
    (mu, cov)
}

/// Eigenvalues and eigenvectors (columns) of a symmetric matrix: nalgebra's Householder
/// tridiagonalisation and implicit QR, O(n³). (A cyclic Jacobi solver on rows of `Vec`s
/// was here: on the 1280-wide embeddings of EfficientNet-Lite0 one Fréchet distance ran for
/// minutes, 2026-12-24.)
pub fn symmetric_eigen(m: &Matrix) -> (Vec<f64>, Matrix) {
    let n = m.len();
    let dm = nalgebra::DMatrix::from_fn(n, n, |i, j| m[i][j]);
    let e = dm.symmetric_eigen();
    let vectors = (0..n).map(|i| (0..n).map(|j| e.eigenvectors[(i, j)]).collect()).collect();
    (e.eigenvalues.iter().copied().collect(), vectors)
}

fn matmul(a: &Matrix, b: &Matrix) -> Matrix {
    let (n, m, k) = (a.len(), b.first().map_or(0, Vec::len), b.len());
    (0..n).map(|i| (0..m).map(|j| (0..k).map(|t| a[i][t] * b[t][j]).sum()).collect()).collect()
}

/// The PSD square root of a symmetric PSD matrix.
fn sqrt_psd(m: &Matrix) -> Matrix {
    let (w, v) = symmetric_eigen(m);
    let n = m.len();
    (0..n).map(|i| (0..n).map(|j| (0..n).map(|k| v[i][k] * w[k].max(0.0).sqrt() * v[j][k]).sum()).collect()).collect()
}

/// Fréchet distance between Gaussian fits of `a` and `b`.
pub fn frechet(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    let ((m1, s1), (m2, s2)) = (mean_cov(a), mean_cov(b));
    let r = sqrt_psd(&s1);
    let inner = matmul(&matmul(&r, &s2), &r);
    let (eig, _) = symmetric_eigen(&inner);
    let tr_sqrt: f64 = eig.iter().map(|e| e.max(0.0).sqrt()).sum();
    let d2: f64 = m1.iter().zip(&m2).map(|(x, y)| (x - y).powi(2)).sum();
    let tr = |s: &Matrix| (0..s.len()).map(|i| s[i][i]).sum::<f64>();
    d2 + tr(&s1) + tr(&s2) - 2.0 * tr_sqrt
}

/// Unbiased MMD² with the KID kernel (xᵀy / d + 1)³.
pub fn kid(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    let d = a.first().map_or(1, Vec::len) as f64;
    let k = |x: &[f32], y: &[f32]| (x.iter().zip(y).map(|(p, q)| f64::from(*p) * f64::from(*q)).sum::<f64>() / d + 1.0).powi(3);
    let within = |s: &[Vec<f32>]| {
        let n = s.len() as f64;
        let mut sum = 0.0;
        for i in 0..s.len() {
            for j in 0..s.len() {
                if i != j {
                    sum += k(&s[i], &s[j]);
                }
            }
        }
        sum / (n * (n - 1.0)).max(1.0)
    };
    let cross: f64 = a.iter().flat_map(|x| b.iter().map(move |y| k(x, y))).sum::<f64>() / (a.len() * b.len()).max(1) as f64;
    within(a) + within(b) - 2.0 * cross
}

/// Held-out accuracy of a logistic-regression classifier telling `a` from `b`: even
/// items train, odd items test; features standardised; full-batch gradient descent.
pub fn domain_accuracy(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    let all: Vec<(&Vec<f32>, f64)> = a.iter().map(|x| (x, 0.0)).chain(b.iter().map(|x| (x, 1.0))).collect();
    let d = all.first().map_or(0, |x| x.0.len());
    let (mut mu, mut sd) = (vec![0f64; d], vec![0f64; d]);
    for (x, _) in &all {
        for i in 0..d {
            mu[i] += f64::from(x[i]) / all.len() as f64;
        }
    }
    for (x, _) in &all {
        for i in 0..d {
            sd[i] += (f64::from(x[i]) - mu[i]).powi(2) / all.len() as f64;
        }
    }
    let z = |x: &[f32]| -> Vec<f64> { (0..d).map(|i| (f64::from(x[i]) - mu[i]) / sd[i].sqrt().max(1e-9)).collect() };
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for (side, set) in [(0.0, a), (1.0, b)] {
        for (i, x) in set.iter().enumerate() {
            if i % 2 == 0 { train.push((z(x), side)) } else { test.push((z(x), side)) }
        }
    }
    let (mut w, mut bias) = (vec![0f64; d], 0f64);
    let lr = 0.5;
    for _ in 0..300 {
        let (mut gw, mut gb) = (vec![0f64; d], 0f64);
        for (x, y) in &train {
            let p = 1.0 / (1.0 + (-(x.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>() + bias)).exp());
            for i in 0..d {
                gw[i] += (p - y) * x[i] / train.len() as f64;
            }
            gb += (p - y) / train.len() as f64;
        }
        for i in 0..d {
            w[i] -= lr * (gw[i] + 1e-3 * w[i]);
        }
        bias -= lr * gb;
    }
    let correct = test.iter().filter(|(x, y)| (x.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>() + bias > 0.0) == (*y > 0.5)).count();
    correct as f64 / test.len().max(1) as f64
}

/// All three figures between `a` and `b`.
pub fn figures(a: &[Vec<f32>], b: &[Vec<f32>]) -> GapFigures {
    let acc = domain_accuracy(a, b);
    GapFigures { frechet: frechet(a, b), kid: kid(a, b), domain_accuracy: acc, proxy_a_distance: (2.0 * (1.0 - 2.0 * (1.0 - acc))).max(0.0) }
}

/// Projects `x` onto its two principal components (the covariance's top eigenvectors),
/// centred on the mean: the coordinates of an embedding scatter plot. Each axis's sign is
/// fixed so that its largest-magnitude loading is positive (the plot does not flip
/// between runs).
pub fn principal_2d(x: &[Vec<f32>]) -> Vec<[f64; 2]> {
    let (mu, cov) = mean_cov(x);
    let (w, v) = symmetric_eigen(&cov);
    let mut order: Vec<usize> = (0..w.len()).collect();
    order.sort_by(|a, b| w[*b].total_cmp(&w[*a]));
    let axis = |k: usize| -> Vec<f64> {
        let Some(&c) = order.get(k) else { return vec![0.0; mu.len()] };
        let col: Vec<f64> = v.iter().map(|row| row[c]).collect();
        let big = col.iter().copied().fold(0.0f64, |m, a| if a.abs() > m.abs() { a } else { m });
        col.into_iter().map(|a| if big < 0.0 { -a } else { a }).collect()
    };
    let (a0, a1) = (axis(0), axis(1));
    let project = |p: &[f32], a: &[f64]| p.iter().zip(&mu).zip(a).map(|((p, m), a)| (f64::from(*p) - m) * a).sum::<f64>();
    x.iter().map(|p| [project(p, &a0), project(p, &a1)]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn principal_axes_follow_the_spread() {
        // Points along (1, 1) with a small spread along (1, −1), offset by (5, 5): the first
        // coordinate is the position along (1, 1)/√2, the second along (1, −1)/√2.
        let x: Vec<Vec<f32>> = [(-2.0f32, 0.1f32), (-1.0, -0.1), (0.0, 0.0), (1.0, -0.1), (2.0, 0.1)].iter().map(|(t, s)| vec![5.0 + t + s, 5.0 + t - s]).collect();
        let p = principal_2d(&x);
        let r2 = std::f64::consts::SQRT_2;
        for (q, (t, s)) in p.iter().zip([(-2.0f64, 0.1f64), (-1.0, -0.1), (0.0, 0.0), (1.0, -0.1), (2.0, 0.1)]) {
            // t and s have zero mean and are uncorrelated, so the coordinates are t·√2 and ±s·√2.
            assert!((q[0] - t * r2).abs() < 1e-5, "{q:?}");
            assert!((q[1].abs() - (s * r2).abs()).abs() < 1e-5, "{q:?}");
        }
    }

    #[test]
    fn frechet_in_one_dimension_is_mean_and_std_difference() {
        // a: mean 1, sample variance 1; b: mean 3, sample variance 4.
        let a: Vec<Vec<f32>> = [0.0f32, 2.0].iter().map(|v| vec![*v]).collect();
        let b: Vec<Vec<f32>> = [1.0f32, 5.0].iter().map(|v| vec![*v]).collect();
        let (va, vb) = (2.0f64, 8.0f64); // (n − 1) denominators: ((−1)² + 1²)/1, ((−2)² + 2²)/1
        let want = (1.0f64 - 3.0).powi(2) + (va.sqrt() - vb.sqrt()).powi(2);
        assert!((frechet(&a, &b) - want).abs() < 1e-9, "{} vs {want}", frechet(&a, &b));
        assert!(frechet(&a, &a).abs() < 1e-9);
    }

    #[test]
    fn frechet_of_diagonal_gaussians() {
        // Independent axes: the distance is the sum over axes of the 1-D distances.
        let a: Vec<Vec<f32>> = vec![vec![0.0, 0.0], vec![2.0, 0.0], vec![0.0, 4.0], vec![2.0, 4.0]];
        let b: Vec<Vec<f32>> = vec![vec![1.0, 1.0], vec![1.0, 1.0], vec![1.0, 1.0], vec![1.0, 1.0]];
        // a: means (1, 2), variances 4/3 and 16/3; b: mean (1, 1), zero variance.
        let want = 1.0 + 4.0 / 3.0 + 16.0 / 3.0;
        assert!((frechet(&a, &b) - want).abs() < 1e-6, "{}", frechet(&a, &b));
    }

    #[test]
    fn eigen_decomposition_of_a_known_matrix() {
        let (mut w, _) = symmetric_eigen(&vec![vec![2.0, 1.0], vec![1.0, 2.0]]);
        w.sort_by(f64::total_cmp);
        assert!((w[0] - 1.0).abs() < 1e-12 && (w[1] - 3.0).abs() < 1e-12);
    }

    #[test]
    fn kid_by_hand() {
        // d = 1, k(x, y) = (xy + 1)³. a = {0, 1}, b = {1}.
        let a = vec![vec![0.0f32], vec![1.0]];
        let b = vec![vec![1.0f32], vec![1.0]];
        // within a: k(0,1) = 1 (twice) / 2 = 1; within b: k(1,1) = 8; cross: (k(0,1)·2 + k(1,1)·2) / 4 = (2 + 16)/4 = 4.5.
        assert!((kid(&a, &b) - (1.0 + 8.0 - 9.0)).abs() < 1e-12);
        assert!(kid(&b, &b).abs() < 1e-12);
    }

    #[test]
    fn domain_classifier_separates_distinct_sets_only() {
        let a: Vec<Vec<f32>> = (0..40).map(|i| vec![(i as f32 * 0.37).sin(), 0.0]).collect();
        let b: Vec<Vec<f32>> = (0..40).map(|i| vec![(i as f32 * 0.37).sin(), 3.0]).collect();
        let f = figures(&a, &b);
        assert_eq!(f.domain_accuracy, 1.0);
        assert!((f.proxy_a_distance - 2.0).abs() < 1e-12);
        let same = figures(&a, &a);
        assert!(same.domain_accuracy <= 0.6, "{}", same.domain_accuracy);
    }
}
