//! Parquet files as rows of plain values, through parquet's record API (no arrow): enough
//! for LeRobot's frames and metadata tables, and a lean build.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use parquet::schema::types::Type;

use crate::LeRobotError;

/// One cell.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Null,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Value>),
    Struct(BTreeMap<String, Value>),
    /// A type LeRobot does not write for the fields robofl reads (shown as text).
    Other(String),
}

impl Value {
    fn of(field: &Field) -> Value {
        match field {
            Field::Null => Value::Null,
            Field::Bool(b) => Value::Bool(*b),
            Field::Byte(v) => Value::Int(*v as i64),
            Field::Short(v) => Value::Int(*v as i64),
            Field::Int(v) => Value::Int(*v as i64),
            Field::Long(v) => Value::Int(*v),
            Field::UByte(v) => Value::Int(*v as i64),
            Field::UShort(v) => Value::Int(*v as i64),
            Field::UInt(v) => Value::Int(*v as i64),
            Field::ULong(v) => Value::Int(*v as i64),
            Field::Float(v) => Value::Float(*v as f64),
            Field::Double(v) => Value::Float(*v),
            Field::Str(s) => Value::Str(s.clone()),
            Field::Bytes(b) => Value::Bytes(b.data().to_vec()),
            Field::Group(row) => {
                Value::Struct(row.get_column_iter().map(|(name, f)| (name.clone(), Value::of(f))).collect())
            }
            Field::ListInternal(list) => Value::List(list.elements().iter().map(Value::of).collect()),
            other => Value::Other(other.to_string()),
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(v) => Some(*v),
            // LeRobot stores some shape-[1] features as one-element lists.
            Value::List(v) if v.len() == 1 => v[0].as_i64(),
            _ => None,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(v) => Some(*v),
            Value::Int(v) => Some(*v as f64),
            Value::Bool(b) => Some(*b as i64 as f64),
            Value::List(v) if v.len() == 1 => v[0].as_f64(),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A flat numeric vector (a list of numbers, or one number).
    pub fn as_f32_vec(&self) -> Option<Vec<f32>> {
        match self {
            Value::List(items) => items.iter().map(|v| v.as_f64().map(|x| x as f32)).collect(),
            v => v.as_f64().map(|x| vec![x as f32]),
        }
    }

    /// A list of strings.
    pub fn as_str_vec(&self) -> Option<Vec<String>> {
        match self {
            Value::List(items) => items.iter().map(|v| v.as_str().map(str::to_string)).collect(),
            _ => None,
        }
    }
}

/// Rows of a parquet file, each a column-name → value map.
pub type Rows = Vec<BTreeMap<String, Value>>;

fn parquet_error(file: &Path, e: impl std::fmt::Display) -> LeRobotError {
    LeRobotError::Parquet { file: file.to_path_buf(), message: e.to_string() }
}

/// Every row of `file`, reading only the top-level `columns` that exist (all columns if
/// `None`); the column names of the file's schema come back too.
pub fn read_rows(file: &Path, columns: Option<&[&str]>) -> Result<(Vec<String>, Rows), LeRobotError> {
    let f = File::open(file).map_err(|source| LeRobotError::Io { file: file.to_path_buf(), source })?;
    let reader = SerializedFileReader::new(f).map_err(|e| parquet_error(file, e))?;
    let schema = reader.metadata().file_metadata().schema();
    let all: Vec<String> = schema.get_fields().iter().map(|t| t.name().to_string()).collect();
    let projection = match columns {
        None => None,
        Some(wanted) => {
            let fields: Vec<Arc<Type>> =
                schema.get_fields().iter().filter(|t| wanted.contains(&t.name())).cloned().collect();
            Some(
                Type::group_type_builder(schema.name())
                    .with_fields(fields)
                    .build()
                    .map_err(|e| parquet_error(file, e))?,
            )
        }
    };
    let iter = reader.get_row_iter(projection).map_err(|e| parquet_error(file, e))?;
    let mut rows = Rows::new();
    for row in iter {
        let row: Row = row.map_err(|e| parquet_error(file, e))?;
        rows.push(row.get_column_iter().map(|(name, f)| (name.clone(), Value::of(f))).collect());
    }
    Ok((all, rows))
}

/// The value of `column` in `row`, or an error naming the file and column.
pub fn cell<'a>(
    file: &Path,
    row: &'a BTreeMap<String, Value>,
    column: &str,
) -> Result<&'a Value, LeRobotError> {
    row.get(column).ok_or_else(|| LeRobotError::field(file, column, "column is missing"))
}
