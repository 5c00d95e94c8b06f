//! Minimum-cost assignment of rows to columns (the Hungarian method, shortest
//! augmenting paths with potentials), for the small matrices of tracking: a track
//! per row, a detection per column, gated pairs left out.

/// The cost matrix of an assignment: `rows × cols`, `None` where a pair may not be
/// matched.
pub struct CostMatrix {
    rows: usize,
    cols: usize,
    costs: Vec<Option<f64>>,
}

/// Cost that stands for a forbidden pair inside the solve: larger than any sum of
/// allowed costs, so a forbidden pair is taken only when nothing else is left,
/// and then dropped from the answer.
const FORBIDDEN_COST: f64 = 1e12;

impl CostMatrix {
    /// A matrix whose every pair is forbidden until set.
    pub fn new(rows: usize, cols: usize) -> Self {
        CostMatrix {
            rows,
            cols,
            costs: vec![None; rows * cols],
        }
    }

    /// Allows pair `(row, col)` at `cost` (finite; others are ignored).
    pub fn set(&mut self, row: usize, col: usize, cost: f64) {
        if row < self.rows && col < self.cols && cost.is_finite() {
            self.costs[row * self.cols + col] = Some(cost);
        }
    }

    fn get(&self, row: usize, col: usize) -> Option<f64> {
        self.costs[row * self.cols + col]
    }
}

/// The allowed `(row, col)` pairs of a minimum-cost assignment: each row and each
/// column at most once; among assignments with the most allowed pairs, the one of
/// least total cost.
pub fn min_cost_assignment(matrix: &CostMatrix) -> Vec<(usize, usize)> {
    if matrix.rows == 0 || matrix.cols == 0 {
        return Vec::new();
    }
    let transposed = matrix.rows > matrix.cols;
    let (n, m) = if transposed {
        (matrix.cols, matrix.rows)
    } else {
        (matrix.rows, matrix.cols)
    };
    let cost = |i: usize, j: usize| {
        let c = if transposed {
            matrix.get(j, i)
        } else {
            matrix.get(i, j)
        };
        c.unwrap_or(FORBIDDEN_COST)
    };
    let column_of_row = hungarian(n, m, cost);
    column_of_row
        .into_iter()
        .enumerate()
        .filter_map(|(i, j)| {
            let (row, col) = if transposed { (j, i) } else { (i, j) };
            matrix.get(row, col).map(|_| (row, col))
        })
        .collect()
}

/// Column of every row of an `n × m` problem with `n <= m` (shortest augmenting
/// paths with row and column potentials, O(n² m)).
fn hungarian(n: usize, m: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // 1-based internally: index 0 of `row_of_col` is the virtual column of the row
    // being inserted.
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    let mut row_of_col = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        row_of_col[0] = i;
        let mut j0 = 0;
        let mut min_to = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = row_of_col[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if used[j] {
                    continue;
                }
                let reduced = cost(i0 - 1, j - 1) - u[i0] - v[j];
                if reduced < min_to[j] {
                    min_to[j] = reduced;
                    way[j] = j0;
                }
                if min_to[j] < delta {
                    delta = min_to[j];
                    j1 = j;
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[row_of_col[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if row_of_col[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of_col[j0] = row_of_col[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut column_of_row = vec![0; n];
    for j in 1..=m {
        if row_of_col[j] > 0 {
            column_of_row[row_of_col[j] - 1] = j - 1;
        }
    }
    column_of_row
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(rows: &[&[Option<f64>]]) -> CostMatrix {
        let mut m = CostMatrix::new(rows.len(), rows[0].len());
        for (i, row) in rows.iter().enumerate() {
            for (j, c) in row.iter().enumerate() {
                if let Some(c) = c {
                    m.set(i, j, *c);
                }
            }
        }
        m
    }

    /// Every assignment of a small square matrix, by brute force.
    fn brute_force_best(costs: &[Vec<f64>]) -> f64 {
        fn go(costs: &[Vec<f64>], row: usize, taken: &mut Vec<bool>) -> f64 {
            if row == costs.len() {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..taken.len() {
                if !taken[j] {
                    taken[j] = true;
                    best = best.min(costs[row][j] + go(costs, row + 1, taken));
                    taken[j] = false;
                }
            }
            best
        }
        go(costs, 0, &mut vec![false; costs[0].len()])
    }

    #[test]
    fn picks_the_cheaper_total_not_the_greedy_first() {
        // Greedy would take (0,0) at 1 and then (1,1) at 10: total 11; the optimum is 2 + 2.
        let m = matrix(&[&[Some(1.0), Some(2.0)], &[Some(2.0), Some(10.0)]]);
        let mut pairs = min_cost_assignment(&m);
        pairs.sort();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
    }

    #[test]
    fn matches_brute_force_on_pseudo_random_matrices() {
        let mut state = 7u64;
        for size in 1..=6 {
            for _ in 0..20 {
                let costs: Vec<Vec<f64>> = (0..size)
                    .map(|_| {
                        (0..size)
                            .map(|_| {
                                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                                (state >> 33) as f64 / (1u64 << 31) as f64
                            })
                            .collect()
                    })
                    .collect();
                let mut m = CostMatrix::new(size, size);
                for (i, row) in costs.iter().enumerate() {
                    for (j, c) in row.iter().enumerate() {
                        m.set(i, j, *c);
                    }
                }
                let pairs = min_cost_assignment(&m);
                assert_eq!(pairs.len(), size);
                let total: f64 = pairs.iter().map(|&(i, j)| costs[i][j]).sum();
                assert!((total - brute_force_best(&costs)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn forbidden_pairs_are_never_returned_and_rectangles_work() {
        let m = matrix(&[&[None, Some(3.0)], &[None, Some(1.0)], &[Some(5.0), None]]);
        let mut pairs = min_cost_assignment(&m);
        pairs.sort();
        assert_eq!(pairs, vec![(1, 1), (2, 0)]);
        let none = matrix(&[&[None, None]]);
        assert!(min_cost_assignment(&none).is_empty());
        assert!(min_cost_assignment(&CostMatrix::new(0, 3)).is_empty());
    }
}
