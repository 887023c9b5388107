//! The controller configuration, in sections (`law`, `limits`, `runtime`, `compensated`,
//! `online`) declared by one table (`table`), with the paper's symbols as field names, and its
//! validation (`validate`).

// Validation happens once, before the loop starts; a config that passes gives a loop that cannot
// divide by zero, index out of range or multiply mismatched shapes.

use nalgebra::{DMatrix, DVector};

use crate::control::geometry::see_h;
use crate::error::ConfigError;

mod table;
#[cfg(test)]
mod tests;
mod validate;

pub use table::{
    CompensatedConfig, ControllerConfig, LawConfig, LimitsConfig, OnlineConfig, RuntimeConfig,
};
pub use validate::{
    condition_number, pseudo_inverse, symmetric_part_eigenvalues, z_row, A_RANGE_N_PER_KPA,
    D_V_MAX_KPA_PER_ML_S, EMA_CUTOFF_MIN_HZ, H_CONDITION_MAX, H_ENTRY_MAX, K_V_MAX_KPA_ML,
    P0_MAX_KPA, STUCK_BAND_MAX_KPA,
};

/// A choice field's enum: each variant with the name Python and TOML spell it, and `NAMES`
/// (in the order of the variants), `name` and `from_name`.
macro_rules! choice_enum {
    (
        $(#[$meta:meta])*
        pub enum $ty:ident { $($(#[$variant_meta:meta])* $variant:ident = $text:literal,)* }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum $ty {
            $($(#[$variant_meta])* $variant,)*
        }

        impl $ty {
            /// The names, in the order of the variants.
            pub const NAMES: [&'static str; [$($text),*].len()] = [$($text),*];

            pub fn name(self) -> &'static str {
                Self::NAMES[self as usize]
            }

            pub fn from_name(name: &str) -> Option<Self> {
                [$(Self::$variant),*].into_iter().find(|v| v.name() == name)
            }
        }
    };
}
pub(crate) use choice_enum;

choice_enum! {
    /// Whether the loop re-calibrates itself while out of contact.
    pub enum OnlineUpdate {
        Off = "off",
        Rls = "rls",
    }
}

choice_enum! {
    /// The force estimator the loop runs.
    pub enum Estimator {
        /// The paper's: P_ext = P - K_V V - D_V q - P_0, f_act = a P_ext.
        Paper = "paper",
        /// The paper's plus what its linear model leaves out: a nonlinear P(V), a transmission
        /// a(V) that changes with inflation, and the piecewise line damping.
        Compensated = "compensated",
    }
}

choice_enum! {
    /// The damping the compensated estimator subtracts.
    pub enum DampingLaw {
        /// D_V q, as the paper's estimator: at the small flows a PI loop holds at steady state
        /// it subtracts less than the piecewise law, which steps to its offset within the
        /// deadband.
        Linear = "linear",
        /// The paper's piecewise law with the fitted offsets and slopes.
        Piecewise = "piecewise",
    }
}

/// An array dimension: n (actuators) or m (Cartesian axes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    N,
    M,
    /// n, or 1 for every actuator.
    NOrOne,
    /// Knots of a compensation table (2 or more).
    Knots,
    /// m n (one row per actuator and Cartesian axis), or none.
    AxisActuator,
}

impl Dim {
    pub fn name(&self) -> &'static str {
        match self {
            Dim::N => "n",
            Dim::M => "m",
            Dim::NOrOne => "n or 1",
            Dim::Knots => "knots",
            Dim::AxisActuator => "m n or 0",
        }
    }
}

/// What a configuration field holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueKind {
    /// A real number (f64).
    Scalar,
    /// A whole number >= 0.
    Int,
    /// A vector of that length.
    Vector(Dim),
    /// A matrix of (rows, columns).
    Matrix(Dim, Dim),
    /// One of these names.
    Choice(&'static [&'static str]),
}

impl ValueKind {
    /// As Python names it: "scalar" | "int" | "vector" | "matrix" | "choice".
    pub fn name(&self) -> &'static str {
        match self {
            ValueKind::Scalar => "scalar",
            ValueKind::Int => "int",
            ValueKind::Vector(_) => "vector",
            ValueKind::Matrix(..) => "matrix",
            ValueKind::Choice(_) => "choice",
        }
    }

    /// "n", "m x n", ..., the names of a choice ("paper|compensated"); "" for a number.
    pub fn shape(&self) -> String {
        match self {
            ValueKind::Scalar | ValueKind::Int => String::new(),
            ValueKind::Vector(len) => len.name().to_string(),
            ValueKind::Matrix(rows, cols) => format!("{} x {}", rows.name(), cols.name()),
            ValueKind::Choice(names) => names.join("|"),
        }
    }
}

/// One field of `ControllerConfig`: its name, kind, unit ("" for counts and dimensionless
/// values), what it is, and a note on its use ("" for none).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: &'static str,
    pub kind: ValueKind,
    pub unit: &'static str,
    pub description: &'static str,
    pub note: &'static str,
}

impl FieldSpec {
    /// One line for people: description, shape, then unit and note in parentheses, e.g.
    /// "stiffness K_V, n x n (kPa/ml)" or "busy-wait before each deadline (us; 0 = sleep only)".
    pub fn summary(&self) -> String {
        let mut line = self.description.to_string();
        let shape = self.kind.shape();
        if !shape.is_empty() {
            line += &format!(", {shape}");
        }
        let aside: Vec<&str> = [self.unit, self.note]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect();
        if !aside.is_empty() {
            line += &format!(" ({})", aside.join("; "));
        }
        line
    }
}

/// The value of one field, for code that reads or writes fields by name (`get`, `set`).
#[derive(Debug, Clone, PartialEq)]
pub enum FieldValue {
    Scalar(f64),
    Int(u64),
    Vector(DVector<f64>),
    Matrix(DMatrix<f64>),
    /// A name of a `ValueKind::Choice`.
    Name(String),
}

/// How a field's Rust type converts to and from a `FieldValue` (`get` and `set`).
pub trait FieldType: Sized {
    fn to_value(&self) -> FieldValue;
    /// The field `name`'s new value; a value of another kind is an error naming the field's
    /// kind (`wrong_kind`).
    fn from_value(name: &str, value: FieldValue) -> Result<Self, ConfigError>;
}

/// The error for a value of another kind than field `name`'s.
fn wrong_kind(name: &str) -> ConfigError {
    match ControllerConfig::field(name) {
        Some(spec) => ConfigError::new(name, format!("must be a {}", spec.kind.name())),
        None => ConfigError::new(name, "unknown configuration field"),
    }
}

/// The fields held as they are: a number, a vector, a matrix, each one `FieldValue` variant.
macro_rules! plain_field {
    ($($ty:ty => $variant:ident),*) => {$(
        impl FieldType for $ty {
            fn to_value(&self) -> FieldValue {
                FieldValue::$variant(self.clone())
            }
            fn from_value(name: &str, value: FieldValue) -> Result<Self, ConfigError> {
                match value {
                    FieldValue::$variant(x) => Ok(x),
                    _ => Err(wrong_kind(name)),
                }
            }
        }
    )*};
}
plain_field!(f64 => Scalar, DVector<f64> => Vector, DMatrix<f64> => Matrix);

/// The whole-number fields: u32 and usize, refusing a value too large for the field.
macro_rules! whole_number_field {
    ($($ty:ty),*) => {$(
        impl FieldType for $ty {
            fn to_value(&self) -> FieldValue {
                FieldValue::Int(*self as u64)
            }
            fn from_value(name: &str, value: FieldValue) -> Result<Self, ConfigError> {
                match value {
                    FieldValue::Int(x) => <$ty>::try_from(x).map_err(|_| {
                        ConfigError::new(name, format!("is too large; got {x}"))
                    }),
                    _ => Err(wrong_kind(name)),
                }
            }
        }
    )*};
}
whole_number_field!(u32, usize);

/// The choice fields: an enum with `NAMES`, `name` and `from_name`.
macro_rules! choice_field {
    ($($ty:ty),*) => {$(
        impl FieldType for $ty {
            fn to_value(&self) -> FieldValue {
                FieldValue::Name(self.name().to_string())
            }
            fn from_value(name: &str, value: FieldValue) -> Result<Self, ConfigError> {
                match value {
                    FieldValue::Name(x) => <$ty>::from_name(&x).ok_or_else(|| {
                        ConfigError::new(
                            name,
                            format!("must be one of {}; got {x:?}", <$ty>::NAMES.join(", ")),
                        )
                    }),
                    _ => Err(wrong_kind(name)),
                }
            }
        }
    )*};
}
choice_field!(Estimator, DampingLaw, OnlineUpdate);

impl LawConfig {
    /// Actuators: the rows of K_V.
    pub fn n(&self) -> usize {
        self.k_v.nrows()
    }

    /// Cartesian axes: the rows of H.
    pub fn m(&self) -> usize {
        self.h.nrows()
    }

    pub fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }
}

impl ControllerConfig {
    /// The spec of the field called `name`.
    pub fn field(name: &str) -> Option<&'static FieldSpec> {
        Self::FIELDS.iter().find(|f| f.name == name)
    }

    /// The paper's configuration by robot name: "sfa" or "see".
    pub fn paper(robot: &str) -> Result<Self, ConfigError> {
        match robot {
            "sfa" => Ok(Self::sfa_paper()),
            "see" => Ok(Self::see_paper()),
            other => Err(ConfigError::new(
                "robot",
                format!("must be 'sfa' or 'see'; got {other:?}"),
            )),
        }
    }

    pub fn n(&self) -> usize {
        self.law.n()
    }

    pub fn m(&self) -> usize {
        self.law.m()
    }

    pub fn period_s(&self) -> f64 {
        self.law.period_s()
    }

    /// The paper's SEE: three SFAs, the paper's K_V estimate, PI control (G_P 1.97, G_I 0.02).
    /// H is the *assumed* geometry: actuators 120 degrees apart, inclined 30 degrees to z.
    pub fn see_paper() -> Self {
        #[rustfmt::skip]
        let k_v = DMatrix::from_row_slice(3, 3, &[
            43.31, 1.94, 1.48,
            0.94, 48.64, 1.39,
            0.36, 1.18, 44.18,
        ]);
        let mut cfg = Self::sfa_paper();
        cfg.law = LawConfig {
            k_v,
            p0: DVector::zeros(3),
            d_v: DMatrix::from_diagonal_element(3, 3, 4.46),
            h: see_h(30.0),
            g_p: DVector::from_element(3, 1.97),
            g_i: DVector::from_element(3, 0.02),
            g_d: DVector::zeros(3),
            ..cfg.law
        };
        cfg
    }
}

/// The sections the control step uses: all but `runtime`, which stays with the loop thread
/// (`ControllerConfig::split`).
#[derive(Debug, Clone, PartialEq)]
pub struct StepConfig {
    pub law: LawConfig,
    pub limits: LimitsConfig,
    pub compensated: CompensatedConfig,
    pub online: OnlineConfig,
}

impl StepConfig {
    pub fn n(&self) -> usize {
        self.law.n()
    }

    pub fn m(&self) -> usize {
        self.law.m()
    }

    pub fn period_s(&self) -> f64 {
        self.law.period_s()
    }
}

impl ControllerConfig {
    /// The control step's sections and the runtime's.
    pub fn split(self) -> (StepConfig, RuntimeConfig) {
        let Self {
            law,
            limits,
            runtime,
            compensated,
            online,
        } = self;
        let step = StepConfig {
            law,
            limits,
            compensated,
            online,
        };
        (step, runtime)
    }
}

impl From<ControllerConfig> for StepConfig {
    fn from(cfg: ControllerConfig) -> Self {
        cfg.split().0
    }
}

/// Element i of a per-actuator vector that may hold one value for all.
pub fn each(v: &DVector<f64>, i: usize) -> f64 {
    if v.len() == 1 {
        v[0]
    } else {
        v[i]
    }
}
