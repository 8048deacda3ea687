//! Stable counting sort by small integer keys, shared by the matcher (features in cell order)
//! and the region scores of `mapdelta-change` (items in row bands).

/// Groups `items` (`(key, item)`) by key, keeping their order within a key: afterwards
/// `out[starts[k] as usize..starts[k + 1] as usize]` are the items of key `k`, for
/// `k < n_keys`; items with a key `>= n_keys` are left out. `items` is walked twice (count,
/// then place); `fill` only initialises `out`'s slots. Both buffers are reused.
pub fn bucket_sort_into<T: Copy>(
    n_keys: usize,
    items: impl Iterator<Item = (usize, T)> + Clone,
    fill: T,
    starts: &mut Vec<u32>,
    out: &mut Vec<T>,
) {
    starts.clear();
    starts.resize(n_keys + 1, 0);
    for (k, _) in items.clone() {
        if let Some(c) = starts.get_mut(k + 1).filter(|_| k < n_keys) {
            *c += 1;
        }
    }
    for i in 1..starts.len() {
        starts[i] += starts[i - 1];
    }
    out.clear();
    out.resize(starts.get(n_keys).copied().unwrap_or(0) as usize, fill);
    // `starts[k]` is key k's next slot while placing, and ends as key k + 1's start.
    for (k, item) in items {
        if let Some(slot) = starts.get_mut(k).filter(|_| k < n_keys) {
            if let Some(o) = out.get_mut(*slot as usize) {
                *o = item;
            }
            *slot += 1;
        }
    }
    starts.copy_within(0..n_keys, 1);
    if let Some(first) = starts.first_mut() {
        *first = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_by_key_stably_and_drops_keys_out_of_range() {
        let items = [
            (2usize, 'a'),
            (0, 'b'),
            (2, 'c'),
            (5, 'x'),
            (1, 'd'),
            (0, 'e'),
            (3, 'y'),
        ];
        let (mut starts, mut out) = (vec![9], vec!['z'; 20]);
        bucket_sort_into(3, items.iter().copied(), '-', &mut starts, &mut out);
        assert_eq!(starts, vec![0, 2, 3, 5]);
        assert_eq!(out, vec!['b', 'e', 'd', 'a', 'c']);
        bucket_sort_into(0, items.iter().copied(), '-', &mut starts, &mut out);
        assert_eq!((starts, out), (vec![0], vec![]));
    }
}
