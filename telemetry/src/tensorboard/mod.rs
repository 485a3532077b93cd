//! TensorBoard event files: TFRecord framing around hand-written `Event` protobuf messages.

mod event;
mod record;
mod writer;

pub use writer::EventWriter;
pub(crate) use writer::now_s;
