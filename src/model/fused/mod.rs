//! Fused CPU ops with hand-written backward; one op per file with its forward, backward and
//! gradient test. Each op is a candle custom op over raw `f32` slices of the CPU storage
//! (threads through rayon, small matmuls through the `gemm` crate candle itself uses), so
//! the autograd graph keeps only the op's inputs and what its backward needs instead of every
//! intermediate of the composed form; on other devices the entry point falls back to the
//! op composed from candle's own kernels.

pub mod mlstm;
