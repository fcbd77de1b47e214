//! [`raw_enum!`](crate::raw_enum): the enumerations that travel as a raw integer.

/// Declares an enumeration that is stored as its raw integer (in shared memory, in a CAN frame)
/// and decoded with a checked accessor.
///
/// ```
/// ipc_types::raw_enum! {
///     /// What a lamp does.
///     #[derive(Debug, Clone, Copy, PartialEq, Eq)]
///     pub enum Lamp: u8 {
///         /// Dark.
///         Off = 0 => "off",
///         /// Lit.
///         On = 1 => "on",
///     }
/// }
/// assert_eq!(Lamp::from_raw(1), Some(Lamp::On));
/// assert_eq!(Lamp::from_raw(2), None);
/// assert_eq!(Lamp::On.raw(), 1);
/// assert_eq!(Lamp::On.name(), "on");
/// assert_eq!(Lamp::ALL, [Lamp::Off, Lamp::On]);
/// assert_eq!(Lamp::VARIANT_NAMES, ["Off", "On"]);
/// ```
///
/// The enumeration gets `#[repr($repr)]` with the values as its discriminants, the attributes
/// written before it (documentation, derives), and:
/// - `ALL`: every variant, in the order written (write them in raw order);
/// - `VARIANT_NAMES`: their Rust names, in the same order;
/// - `from_raw(v) -> Option<Self>`: the variant of raw value `v`, `None` for an unknown one;
/// - `raw(self) -> $repr`: the raw value;
/// - `name(self) -> &'static str`, only when every variant has a `=> "name"`.
///
/// The values are the wire format: changing one changes what other builds read.
#[macro_export]
macro_rules! raw_enum {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident: $repr:ident {
            $(
                $(#[$vmeta:meta])*
                $variant:ident = $value:literal => $text:literal
            ),+ $(,)?
        }
    ) => {
        $crate::raw_enum! {
            $(#[$meta])*
            $vis enum $name: $repr {
                $( $(#[$vmeta])* $variant = $value, )+
            }
        }

        impl $name {
            /// The name for logs, status and display.
            $vis const fn name(self) -> &'static str {
                match self {
                    $( Self::$variant => $text, )+
                }
            }
        }
    };
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident: $repr:ident {
            $(
                $(#[$vmeta:meta])*
                $variant:ident = $value:literal
            ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr($repr)]
        $vis enum $name {
            $( $(#[$vmeta])* $variant = $value, )+
        }

        impl $name {
            /// Every variant, in raw order.
            $vis const ALL: [Self; [$(stringify!($variant)),+].len()] = [$(Self::$variant),+];

            /// The variants' names as written in Rust (`Hold`, `EStop`), in the order of `ALL`
            /// (the recorder's protobuf enum values).
            $vis const VARIANT_NAMES: [&'static str; [$(stringify!($variant)),+].len()] =
                [$(stringify!($variant)),+];

            /// Decodes a raw value; `None` for an unknown one.
            $vis const fn from_raw(v: $repr) -> Option<Self> {
                match v {
                    $( $value => Some(Self::$variant), )+
                    _ => None,
                }
            }

            /// The raw value.
            $vis const fn raw(self) -> $repr {
                self as $repr
            }
        }
    };
}
