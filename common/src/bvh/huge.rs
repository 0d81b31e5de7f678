//! The BVH's nodes and triangles in memory the kernel is asked to back with 2 MiB pages
//! (`madvise(MADV_HUGEPAGE)`, which transparent huge pages honour when set to `madvise` or
//! `always`). On a large scene a traversal's loads land anywhere in hundreds of megabytes:
//! with 4 KiB pages nearly every cache miss is a TLB miss too, and a prefetch waits for the
//! page walk before its fetch can start. Only the pages change: the values, and so every
//! result, are the same as in a `Vec`.

use std::ops::Deref;

use bytemuck::Pod;

/// Arrays smaller than this stay on the ordinary heap: they span few pages anyway.
const MAPPED_FROM_BYTES: usize = 2 << 20;

/// An immutable array of `T`, in an anonymous mapping advised to use huge pages when it is
/// large, else (or when mapping fails) in a `Vec`.
pub(super) enum HugeSlice<T: Pod> {
    Mapped(memmap2::Mmap),
    Heap(Vec<T>),
}

impl<T: Pod> HugeSlice<T> {
    /// The elements of `items`, moved into huge-page memory where that is worth it.
    pub fn new(items: Vec<T>) -> Self {
        let bytes = std::mem::size_of_val(items.as_slice());
        if bytes < MAPPED_FROM_BYTES {
            return HugeSlice::Heap(items);
        }
        let Ok(mut map) = memmap2::MmapMut::map_anon(bytes) else {
            return HugeSlice::Heap(items);
        };
        // Advised before the first touch, so the copy below faults in huge pages. A kernel
        // that refuses leaves ordinary pages: slower, never wrong.
        #[cfg(target_os = "linux")]
        if let Err(e) = map.advise(memmap2::Advice::HugePage) {
            tracing::debug!("huge pages not advised for the BVH: {e}");
        }
        map.copy_from_slice(bytemuck::cast_slice(&items));
        match map.make_read_only() {
            Ok(map) => HugeSlice::Mapped(map),
            Err(_) => HugeSlice::Heap(items),
        }
    }
}

impl<T: Pod> Deref for HugeSlice<T> {
    type Target = [T];

    #[inline(always)]
    fn deref(&self) -> &[T] {
        match self {
            // The mapping is page-aligned, so the cast cannot fail on alignment.
            HugeSlice::Mapped(map) => bytemuck::cast_slice(&map[..]),
            HugeSlice::Heap(v) => v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_and_small_arrays_keep_their_values() {
        for n in [0usize, 1, 1000, 3 << 20] {
            let items: Vec<[u32; 3]> = (0..n as u32).map(|i| [i, i ^ 0x5555, !i]).collect();
            let huge = HugeSlice::new(items.clone());
            assert_eq!(&*huge, items.as_slice(), "{n} items");
            assert_eq!(
                matches!(huge, HugeSlice::Mapped(_)),
                n * 12 >= MAPPED_FROM_BYTES,
                "{n} items mapped only when large"
            );
        }
    }
}
