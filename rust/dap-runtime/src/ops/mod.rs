//! Tensor ops of the forward pass, each matching its PyTorch counterpart in eval mode.
//! See docs/RUNTIME.md for semantics and the golden parity tests.

pub mod activation;
pub mod attention;
pub mod conv;
pub mod conv_input;
pub mod linear;
pub mod matmul;
pub mod norm;
pub mod position;
pub mod reduce;
pub mod gemm;
pub mod transformer;
pub mod winograd;

pub use activation::{leaky_relu, relu, softmax_in_place, softmax_last, Activation, LEAKY_SLOPE};
pub use attention::{AttnMask, MultiheadAttention};
pub use conv::{Conv1d, Conv2d};
pub use conv_input::ConvGeom;
pub(crate) use conv_input::ConvInput;
pub use linear::Linear;
pub use matmul::{matmul, matmul_into, RhsLayout};
pub use norm::{BatchNorm, LayerNorm, NORM_EPS};
pub use position::{add_position_encoding, sinusoidal_table};
pub use reduce::{argmax, argmax_last, argmax_masked, cosine_similarity, cosine_similarity_rows, COSINE_EPS};
pub use transformer::{
    DecoderMasks, TransformerDecoder, TransformerDecoderLayer, TransformerDims, TransformerEncoder,
    TransformerEncoderLayer,
};
