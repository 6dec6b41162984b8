//! Packed weights in 64-byte aligned memory, so that no vector load of a
//! panel straddles two cache lines (a `Vec<f32>`'s buffer is only 16-byte
//! aligned, and three in four of its 64-byte loads would).

/// `len` values of `T` (f32, or bfloat16 bits) in 64-byte aligned lines.
#[derive(Debug, Clone)]
pub(super) struct Aligned<T> {
    lines: Vec<Line>,
    len: usize,
    _values: std::marker::PhantomData<T>,
}

#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

impl<T: Copy> Aligned<T> {
    /// `len` values of all-zero bytes (0.0 for f32 and bfloat16).
    pub(super) fn zeros(len: usize) -> Self {
        assert!(64 % std::mem::size_of::<T>() == 0 && std::mem::align_of::<T>() <= 64);
        let lines = vec![Line([0; 64]); (len * std::mem::size_of::<T>()).div_ceil(64)];
        Self { lines, len, _values: std::marker::PhantomData }
    }

    pub(super) fn as_slice(&self) -> &[T] {
        // SAFETY: the lines hold at least `len` values of `T`, plain data
        // (f32, u16) for which every bit pattern is valid.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }

    pub(super) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as for `as_slice`, and borrowed mutably.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_aligned_and_zeroed() {
        for len in [1, 15, 16, 17, 1000] {
            let mut a = Aligned::<f32>::zeros(len);
            assert_eq!(a.as_slice().as_ptr() as usize % 64, 0);
            assert_eq!(a.as_slice().len(), len);
            assert!(a.as_slice().iter().all(|&v| v == 0.0));
            a.as_mut_slice()[len - 1] = 2.0;
            assert_eq!(a.as_slice()[len - 1], 2.0);
        }
        assert_eq!(Aligned::<u16>::zeros(33).as_slice().len(), 33);
    }
}
