//! One entry point for "what is this frame?", used by `fibvla-piper decode`.

use serde_json::Value;

use super::command::Command;
use super::error::DecodeError;
use super::feedback::Feedback;
use super::frame::CanFrame;
use super::ids;

/// A decoded Piper frame of either direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Message {
    /// A host → arm frame.
    Command(Command),
    /// An arm → host frame.
    Feedback(Feedback),
}

impl Message {
    /// The JSON of the command or feedback inside.
    pub fn to_json(&self) -> Value {
        match self {
            Message::Command(c) => c.to_json(),
            Message::Feedback(f) => f.to_json(),
        }
    }
}

/// Decodes by id. Ids used in both directions are resolved as follows: the
/// control frames 0x151/0x155–0x159 are reported as commands (in linkage mode
/// a leader arm sends the same bytes; [`Feedback::decode`] reports those as
/// `Feedback::Linkage`), and 0x4AF is the firmware request when its payload is
/// exactly `01 00 00 00 00 00 00 00`, otherwise a chunk of the firmware answer.
pub fn decode_any(frame: &CanFrame) -> Result<Message, DecodeError> {
    if frame.id() == ids::FIRMWARE {
        return if frame.data() == [1, 0, 0, 0, 0, 0, 0, 0] {
            Ok(Message::Command(Command::FirmwareRequest))
        } else {
            Feedback::decode(frame).map(Message::Feedback)
        };
    }
    match Command::decode(frame) {
        Err(DecodeError::UnknownId(_)) => Feedback::decode(frame).map(Message::Feedback),
        other => other.map(Message::Command),
    }
}
