//! The Piper's one-byte enumerations, by name. Unknown values are kept (as
//! `Other(n)`) so a newer firmware's frame still decodes; but a value to
//! send (deserialized, as `can encode` reads its fields) must be one the
//! protocol defines.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A name that is none of a field's names, nor a number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{text}` is not a {field}; one of {} or a number", names.join(", "))]
pub struct UnknownCode {
    pub text: String,
    pub field: &'static str,
    pub names: &'static [&'static str],
}

macro_rules! code_enum {
    ($(#[$doc:meta])* $name:ident { $($variant:ident = $value:literal => $text:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum $name {
            $($variant,)+
            Other(u8),
        }

        impl $name {
            pub fn from_u8(v: u8) -> Self {
                match v {
                    $($value => Self::$variant,)+
                    v => Self::Other(v),
                }
            }

            pub fn to_u8(self) -> u8 {
                match self {
                    $(Self::$variant => $value,)+
                    Self::Other(v) => v,
                }
            }

            pub fn name(self) -> String {
                match self {
                    $(Self::$variant => $text.to_string(),)+
                    Self::Other(v) => format!("{v:#04x}"),
                }
            }

            pub fn parse(text: &str) -> Result<Self, UnknownCode> {
                match text {
                    $($text => Ok(Self::$variant),)+
                    t => parse_number(t).map(Self::from_u8).ok_or_else(|| UnknownCode {
                        text: t.to_string(),
                        field: stringify!($name),
                        names: &[$($text),+],
                    }),
                }
            }
        }

        /// The zero code, which is the "nothing set" value of every field here.
        impl Default for $name {
            fn default() -> Self {
                Self::from_u8(0)
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(&self.name())
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                #[derive(Deserialize)]
                #[serde(untagged)]
                enum Raw { Text(String), Number(u8) }
                let v = match Raw::deserialize(d)? {
                    Raw::Text(t) => Self::parse(&t).map_err(serde::de::Error::custom)?,
                    Raw::Number(n) => Self::from_u8(n),
                };
                if let Self::Other(n) = v {
                    let valid = [$(format!("{} ({:#04x})", $text, $value)),+];
                    return Err(serde::de::Error::custom(format!(
                        "{n:#04x} is not a {} the protocol defines; one of {}",
                        stringify!($name),
                        valid.join(", ")
                    )));
                }
                Ok(v)
            }
        }
    };
}

fn parse_number(t: &str) -> Option<u8> {
    match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u8::from_str_radix(hex, 16).ok(),
        None => t.parse().ok(),
    }
}

code_enum!(
    /// Who commands the arm (0x2A1 byte 0, 0x151 byte 0).
    CtrlMode {
        Standby = 0x00 => "standby",
        Can = 0x01 => "can",
        Teaching = 0x02 => "teaching",
        Ethernet = 0x03 => "ethernet",
        Wifi = 0x04 => "wifi",
        Remote = 0x05 => "remote",
        LinkageTeaching = 0x06 => "linkage-teaching",
        Offline = 0x07 => "offline",
    }
);

code_enum!(
    /// The arm's condition (0x2A1 byte 1).
    ArmStatus {
        Normal = 0x00 => "normal",
        EStop = 0x01 => "estop",
        NoSolution = 0x02 => "no-solution",
        Singularity = 0x03 => "singularity",
        TargetOverLimit = 0x04 => "target-over-limit",
        JointCommError = 0x05 => "joint-comm-error",
        BrakeNotReleased = 0x06 => "brake-not-released",
        Collision = 0x07 => "collision",
        TeachOverspeed = 0x08 => "teach-overspeed",
        JointStatusError = 0x09 => "joint-status-error",
        OtherError = 0x0A => "other-error",
        TeachRecord = 0x0B => "teach-record",
        TeachExecute = 0x0C => "teach-execute",
        TeachPause = 0x0D => "teach-pause",
        ControllerOverTemperature = 0x0E => "controller-over-temperature",
        ResistorOverTemperature = 0x0F => "resistor-over-temperature",
    }
);

impl ArmStatus {
    /// States in which the arm does not move as commanded.
    pub fn is_fault(self) -> bool {
        !matches!(self, Self::Normal | Self::TeachRecord | Self::TeachExecute | Self::TeachPause)
    }
}

code_enum!(
    /// Motion type (0x151 byte 1, 0x2A1 byte 2).
    MoveMode {
        P = 0x00 => "move-p",
        J = 0x01 => "move-j",
        L = 0x02 => "move-l",
        C = 0x03 => "move-c",
        M = 0x04 => "move-m",
        Cpv = 0x05 => "move-cpv",
    }
);

code_enum!(
    /// 0x151 byte 3: position-velocity servoing or MIT ("high follow").
    MitMode {
        PositionVelocity = 0x00 => "position-velocity",
        Mit = 0xAD => "mit",
        Invalid = 0xFF => "invalid",
    }
);

code_enum!(
    /// 0x150 byte 0.
    EmergencyStop {
        None = 0x00 => "none",
        Stop = 0x01 => "stop",
        Resume = 0x02 => "resume",
    }
);

code_enum!(
    /// 0x470 byte 0: the arm's part in a leader/follower pair.
    LinkageRole {
        Invalid = 0x00 => "invalid",
        Leader = 0xFA => "leader",
        Follower = 0xFC => "follower",
    }
);

code_enum!(
    /// 0x159 byte 6.
    GripperCode {
        Disable = 0x00 => "disable",
        Enable = 0x01 => "enable",
        DisableClearError = 0x02 => "disable-clear-error",
        EnableClearError = 0x03 => "enable-clear-error",
    }
);
