//! Transparent huge pages for the in-process trajectory log.
//!
//! The paper run logs 40,001 rows of six boats, 52 MB that the first stage writes while it
//! steps. Each 4 KB page costs a page fault at its first write: about 13,000 faults. On the
//! 2-core machine of docs/performance.md a loop first-touching 52 MB that way takes 45-52 ms.
//! Where the kernel offers transparent huge pages on request
//! (`/sys/kernel/mm/transparent_hugepage/enabled` is `always` or `madvise`), the log's buffers
//! are advised `MADV_HUGEPAGE`, and the whole 2 MB pages inside them fault 2 MB at a time. The
//! buffers' starts before their first whole 2 MB page still fault 4 KB at a time (a `Vec`'s
//! buffer starts where the allocator puts it); with 2 MB of spare room at the end
//! ([`vec_with_capacity`]) the paper run's log takes about 2,300-3,200 faults instead of
//! 13,800.

/// Buffers smaller than this are left alone (a huge page is 2 MB; a smaller buffer holds none).
pub const MIN_BYTES: usize = 4 << 20;

/// What [`advise`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advice {
    /// The buffer's pages were advised `MADV_HUGEPAGE`.
    Advised,
    /// The buffer is smaller than [`MIN_BYTES`].
    TooSmall,
    /// The kernel refused the advice (no transparent huge pages), or this is not Linux: the
    /// pages stay small, nothing else changes.
    Refused,
}

/// Size of a huge page (x86-64 and aarch64 with 4 KB base pages).
const HUGE_PAGE: usize = 2 << 20;

/// An empty `Vec` with room for `n` elements, advised huge pages ([`advise`]). Where the `n`
/// elements take [`MIN_BYTES`] or more it has room for 2 MB more: the huge page that the `n`
/// elements end in then lies wholly inside the buffer, so it is a huge page too (the kernel
/// backs only whole 2 MB pages of a range with huge pages). The spare capacity is never
/// written; at most the rest of that last huge page is backed by memory.
pub fn vec_with_capacity<T>(n: usize) -> Vec<T> {
    let size = std::mem::size_of::<T>().max(1);
    let spare = if n.saturating_mul(size) >= MIN_BYTES {
        HUGE_PAGE.div_ceil(size)
    } else {
        0
    };
    let v = Vec::with_capacity(n + spare);
    advise(&v);
    v
}

/// Ask the kernel to back `v`'s allocation (its whole capacity, rounded inwards to 4 KB pages)
/// with transparent huge pages. Contents, length and capacity are unchanged; only how the
/// kernel backs the pages, and so how many faults their first writes take, changes.
pub fn advise<T>(v: &Vec<T>) -> Advice {
    let bytes = v.capacity() * std::mem::size_of::<T>();
    if bytes < MIN_BYTES {
        return Advice::TooSmall;
    }
    advise_range(v.as_ptr() as usize, bytes)
}

#[cfg(target_os = "linux")]
fn advise_range(addr: usize, bytes: usize) -> Advice {
    const PAGE: usize = 4096;
    let start = addr.next_multiple_of(PAGE);
    let end = (addr + bytes) / PAGE * PAGE;
    if end <= start {
        return Advice::TooSmall;
    }
    // SAFETY: [start, end) lies inside one live allocation of the caller's `Vec` (its buffer,
    // rounded inwards to whole pages), which the shared borrow keeps alive for the call.
    // MADV_HUGEPAGE neither reads nor writes the memory nor changes what it holds: it only
    // marks the range as eligible for huge pages (madvise(2)).
    #[allow(unsafe_code)]
    let rc = unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
    if rc == 0 {
        Advice::Advised
    } else {
        Advice::Refused
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_range(_addr: usize, _bytes: usize) -> Advice {
    Advice::Refused
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_buffers_are_left_alone() {
        let v: Vec<u8> = Vec::with_capacity(MIN_BYTES - 1);
        assert_eq!(advise(&v), Advice::TooSmall);
        let empty: Vec<f64> = Vec::new();
        assert_eq!(advise(&empty), Advice::TooSmall);
    }

    #[test]
    fn big_buffers_get_a_huge_page_of_spare_room_small_ones_none() {
        let big: Vec<[u8; 216]> = vec_with_capacity(40_001);
        assert!(
            big.capacity() >= 40_001 + HUGE_PAGE / 216,
            "{}",
            big.capacity()
        );
        assert!(big.is_empty());
        let small: Vec<f64> = vec_with_capacity(40_001);
        assert_eq!(small.capacity(), 40_001);
    }

    #[test]
    fn advised_buffers_keep_their_contents() {
        let mut v: Vec<u64> = Vec::with_capacity(MIN_BYTES);
        v.extend(0..1000);
        let advice = advise(&v);
        assert_ne!(advice, Advice::TooSmall);
        // Written after the advice, across the whole capacity.
        v.extend(1000..MIN_BYTES as u64);
        assert_eq!(v.len(), MIN_BYTES);
        assert!(v.iter().enumerate().all(|(i, &x)| x == i as u64));
    }

    /// Where the kernel offers huge pages on request, the advice is taken.
    #[cfg(target_os = "linux")]
    #[test]
    fn the_kernel_takes_the_advice_where_it_offers_huge_pages() {
        let setting = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled")
            .unwrap_or_default();
        let offered = setting.contains("[always]") || setting.contains("[madvise]");
        let v: Vec<u8> = Vec::with_capacity(2 * MIN_BYTES);
        let advice = advise(&v);
        if offered {
            assert_eq!(advice, Advice::Advised, "THP setting: {setting}");
        } else {
            assert_ne!(advice, Advice::TooSmall);
        }
    }
}
