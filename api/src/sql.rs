//! How the contract's types sit in the server's database, through sqlx's `Any` driver (one
//! store over SQLite and PostgreSQL): the enums as their text spelling, JSON columns as text.
//!
//! N.B. `derive(sqlx::Type)` implements only the concrete drivers, not `Any`, and `Any` has no
//! JSON type; these impls are what the store's rows decode with on either engine.

use serde::de::DeserializeOwned;
use sqlx::any::{Any, AnyTypeInfo};
use sqlx::decode::Decode;
use sqlx::encode::{Encode, IsNull};
use sqlx::error::BoxDynError;
use sqlx::{Database, Type};

/// Implements `Type`, `Encode` and `Decode` for `Any` on enums stored as their serde spelling.
macro_rules! text_enum {
    ($($ty:ty),+ $(,)?) => {$(
        impl Type<Any> for $ty {
            fn type_info() -> AnyTypeInfo {
                <str as Type<Any>>::type_info()
            }

            fn compatible(ty: &AnyTypeInfo) -> bool {
                <str as Type<Any>>::compatible(ty)
            }
        }

        impl<'q> Encode<'q, Any> for $ty {
            fn encode_by_ref(
                &self,
                buf: &mut <Any as Database>::ArgumentBuffer<'q>,
            ) -> Result<IsNull, BoxDynError> {
                let text = match serde_json::to_value(self)? {
                    serde_json::Value::String(s) => s,
                    other => return Err(format!("{other} is not a text spelling").into()),
                };
                <String as Encode<'q, Any>>::encode(text, buf)
            }
        }

        impl<'r> Decode<'r, Any> for $ty {
            fn decode(value: <Any as Database>::ValueRef<'r>) -> Result<Self, BoxDynError> {
                let text = <String as Decode<'r, Any>>::decode(value)?;
                Ok(serde_json::from_value(serde_json::Value::String(text))?)
            }
        }
    )+};
}

text_enum!(
    crate::spec::StageKind,
    crate::checkpoint::CheckpointKind,
    crate::status::ChainStatus,
    crate::status::StageStatus,
    crate::status::LeaseStatus,
    crate::status::EvaluationStatus,
);

/// A JSON document stored as text: what `#[sqlx(try_from = "JsonText")]` fields decode from.
#[derive(Debug, Clone)]
pub struct JsonText(pub String);

impl Type<Any> for JsonText {
    fn type_info() -> AnyTypeInfo {
        <str as Type<Any>>::type_info()
    }

    fn compatible(ty: &AnyTypeInfo) -> bool {
        <str as Type<Any>>::compatible(ty)
    }
}

impl<'r> Decode<'r, Any> for JsonText {
    fn decode(value: <Any as Database>::ValueRef<'r>) -> Result<Self, BoxDynError> {
        Ok(JsonText(<String as Decode<'r, Any>>::decode(value)?))
    }
}

impl JsonText {
    fn parse<T: DeserializeOwned>(&self) -> Result<T, serde_json::Error> {
        serde_json::from_str(&self.0)
    }
}

/// Implements `TryFrom<JsonText>` for the types the views keep in JSON columns.
macro_rules! json_column {
    ($($ty:ty),+ $(,)?) => {$(
        impl TryFrom<JsonText> for $ty {
            type Error = serde_json::Error;

            fn try_from(text: JsonText) -> Result<Self, Self::Error> {
                text.parse()
            }
        }
    )+};
}

json_column!(
    serde_json::Value,
    Vec<crate::placement::Need>,
    std::collections::BTreeMap<String, String>,
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::status::StageStatus;

    #[test]
    fn json_columns_read_what_serde_wrote_and_refuse_what_it_did_not() {
        let labels: std::collections::BTreeMap<String, String> =
            JsonText(r#"{"gpu":"","cores":"8"}"#.into())
                .try_into()
                .unwrap();
        assert_eq!(labels["cores"], "8");
        let bad: Result<Vec<crate::placement::Need>, _> = JsonText("{".into()).try_into();
        assert!(bad.is_err());
        assert_eq!(
            serde_json::to_value(StageStatus::Succeeded).unwrap(),
            "succeeded"
        );
    }
}
