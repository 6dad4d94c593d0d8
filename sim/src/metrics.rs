//! Partition-comparison metrics: contingency table, entropy, mutual
//! information and normalised mutual information (NMI).
//!
//! Labels are arbitrary `usize` values; only equality matters, so every
//! function here is invariant to relabelling either partition. Logarithms are
//! natural (nats); NMI itself is unit-free.

/// Counts of co-occurring labels of two labelings of the same items.
///
/// Row `r` stands for the label `row_labels[r]` of the first labeling, column
/// `c` for `col_labels[c]` of the second; both label lists are sorted
/// ascending and hold only labels that occur.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ContingencyTable {
    /// Distinct labels of the first labeling, ascending.
    pub row_labels: Vec<usize>,
    /// Distinct labels of the second labeling, ascending.
    pub col_labels: Vec<usize>,
    /// `row_labels.len() × col_labels.len()` counts, row-major.
    pub counts: Vec<usize>,
}

fn distinct_sorted(labels: &[usize]) -> Vec<usize> {
    let mut v = labels.to_vec();
    v.sort_unstable();
    v.dedup();
    v
}

fn label_index(sorted: &[usize], label: usize) -> usize {
    sorted
        .binary_search(&label)
        .expect("label is in its own distinct list")
}

impl ContingencyTable {
    /// Builds the table of `a` against `b`.
    ///
    /// # Panics
    /// If `a` and `b` have different lengths.
    pub fn new(a: &[usize], b: &[usize]) -> Self {
        assert_eq!(
            a.len(),
            b.len(),
            "contingency table: labelings have different lengths"
        );
        let row_labels = distinct_sorted(a);
        let col_labels = distinct_sorted(b);
        let cols = col_labels.len();
        let mut counts = vec![0; row_labels.len() * cols];
        for (&x, &y) in a.iter().zip(b) {
            counts[label_index(&row_labels, x) * cols + label_index(&col_labels, y)] += 1;
        }
        ContingencyTable {
            row_labels,
            col_labels,
            counts,
        }
    }

    /// Number of distinct labels of the first labeling.
    pub fn rows(&self) -> usize {
        self.row_labels.len()
    }

    /// Number of distinct labels of the second labeling.
    pub fn cols(&self) -> usize {
        self.col_labels.len()
    }

    /// Count of items in row `r` and column `c`.
    pub fn get(&self, r: usize, c: usize) -> usize {
        self.counts[r * self.cols() + c]
    }

    /// Number of items.
    pub fn total(&self) -> usize {
        self.counts.iter().sum()
    }

    /// Cluster sizes of the first labeling (one per row).
    pub fn row_sums(&self) -> Vec<usize> {
        self.counts
            .chunks(self.cols().max(1))
            .take(self.rows())
            .map(|row| row.iter().sum())
            .collect()
    }

    /// Cluster sizes of the second labeling (one per column).
    pub fn col_sums(&self) -> Vec<usize> {
        let cols = self.cols();
        let mut sums = vec![0; cols];
        for (i, &n) in self.counts.iter().enumerate() {
            sums[i % cols] += n;
        }
        sums
    }

    /// Mutual information `I(X;Y)` in nats of the two labelings.
    pub fn mutual_information(&self) -> f64 {
        let n = self.total();
        if n == 0 {
            return 0.0;
        }
        let n = n as f64;
        let rs = self.row_sums();
        let cs = self.col_sums();
        let mut mi = 0.0;
        for (r, &ar) in rs.iter().enumerate() {
            for (c, &bc) in cs.iter().enumerate() {
                let nij = self.get(r, c);
                if nij > 0 {
                    let nij = nij as f64;
                    mi += nij / n * (n * nij / (ar as f64 * bc as f64)).ln();
                }
            }
        }
        // Rounding can push an exactly-zero MI slightly negative.
        mi.max(0.0)
    }
}

fn entropy_of_counts(counts: &[usize]) -> f64 {
    let n: usize = counts.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let n = n as f64;
    counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n;
            -p * p.ln()
        })
        .sum()
}

/// Shannon entropy `H(X)` in nats of a labeling (0 for an empty or
/// single-cluster labeling).
pub fn entropy(labels: &[usize]) -> f64 {
    let distinct = distinct_sorted(labels);
    let mut counts = vec![0; distinct.len()];
    for &l in labels {
        counts[label_index(&distinct, l)] += 1;
    }
    entropy_of_counts(&counts)
}

/// Mutual information `I(X;Y)` in nats of two labelings of the same items.
///
/// # Panics
/// If `a` and `b` have different lengths.
pub fn mutual_information(a: &[usize], b: &[usize]) -> f64 {
    ContingencyTable::new(a, b).mutual_information()
}

/// Normalised mutual information `2 I(X;Y) / (H(X) + H(Y))`, in [0, 1],
/// invariant to label permutation.
///
/// Degenerate cases, where `H(X) + H(Y) = 0`: both labelings put every item
/// in one cluster (or are empty), so they are the same partition and the
/// result is 1.0. When only one labeling is single-cluster the formula
/// applies unchanged and gives 0.0 (`I = 0`, denominator > 0), as in
/// scikit-learn's arithmetic NMI. The result is clamped to [0, 1] against
/// rounding.
///
/// # Panics
/// If `a` and `b` have different lengths.
pub fn nmi(a: &[usize], b: &[usize]) -> f64 {
    let table = ContingencyTable::new(a, b);
    let ha = entropy_of_counts(&table.row_sums());
    let hb = entropy_of_counts(&table.col_sums());
    let denom = ha + hb;
    if denom <= 0.0 {
        return 1.0;
    }
    (2.0 * table.mutual_information() / denom).clamp(0.0, 1.0)
}
