//! Minibatches that batch norm can train on.

/// `order` in chunks of `size` (at least 1); with `batch_norm`, a chunk of a
/// single item (only the last can be one, or every chunk when `size` is 1)
/// is left out.
///
/// Batch norm in training mode normalises each channel over the batch (and
/// its pixels). With one value per channel (one sample through a feature
/// layer, or one frame through DeepLabV3's image-pooling branch) torch's
/// kernel outputs zeros and sets the running variance to NaN: its unbiased
/// estimate divides by n - 1 = 0. Every eval-mode forward after that is NaN,
/// and its argmax class 0. PyTorch's Python module refuses such a batch; the
/// C++ kernel tch calls does not. With a shuffled order the item left out
/// lands in a full chunk on another pass.
pub fn minibatches<T>(order: &[T], size: usize, batch_norm: bool) -> impl Iterator<Item = &[T]> {
    order.chunks(size.max(1)).filter(move |c| !batch_norm || c.len() > 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lone_last_item_is_left_out_only_for_batch_norm() {
        let order: Vec<u32> = (0..66).collect();
        let lens = |n: usize, size: usize, bn: bool| -> Vec<usize> {
            minibatches(&order[..n], size, bn).map(<[u32]>::len).collect()
        };
        assert_eq!(lens(65, 32, true), [32, 32]);
        assert_eq!(lens(65, 32, false), [32, 32, 1]);
        assert_eq!(lens(66, 32, true), [32, 32, 2]);
        assert_eq!(lens(64, 32, true), [32, 32]);
        assert_eq!(lens(1, 32, true), Vec::<usize>::new());
        assert_eq!(lens(3, 1, true), Vec::<usize>::new());
        assert_eq!(lens(3, 0, false), [1, 1, 1], "size 0 is taken as 1");
        let items: Vec<u32> = minibatches(&order[..65], 32, true).flatten().copied().collect();
        assert_eq!(items, (0..64).collect::<Vec<_>>(), "in order, only the last item left out");
    }
}
