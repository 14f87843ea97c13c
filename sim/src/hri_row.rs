//! One row of an HRI map (`map.csv` of `sim hri-map`, read back by `deploy eval`): the outcome
//! of the runs with the robot fixed at one position, or without a robot. The columns are
//! `x,y,runs,mean,sd,raw_mean,values`; the serde attributes below fix how each is written, so
//! the files stay byte-identical to the maps already published.

use serde::{Deserialize, Deserializer, Serializer};

/// One HRI-map row. `position` is `None` for the no-robot baseline (written `none,none`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HriRow {
    #[serde(serialize_with = "coordinate", deserialize_with = "parse_coordinate")]
    pub x: Option<f32>,
    #[serde(serialize_with = "coordinate", deserialize_with = "parse_coordinate")]
    pub y: Option<f32>,
    /// How many runs (seeds) the position had.
    pub runs: usize,
    /// Mean accumulated outflow over the runs.
    #[serde(serialize_with = "decimals::<3, _>")]
    pub mean: f64,
    /// Sample standard deviation of the accumulated outflow.
    #[serde(serialize_with = "decimals::<3, _>")]
    pub sd: f64,
    /// Mean raw exit count.
    #[serde(serialize_with = "decimals::<2, _>")]
    pub raw_mean: f64,
    /// Each run's accumulated outflow, `;`-separated.
    #[serde(serialize_with = "run_values", deserialize_with = "parse_run_values")]
    pub values: Vec<f64>,
}

impl HriRow {
    /// The header line `sim hri-map` writes first, also when there are no rows yet.
    pub const HEADER: [&'static str; 7] = ["x", "y", "runs", "mean", "sd", "raw_mean", "values"];

    /// The row of `values` (one accumulated outflow per run, at least one) at `position`.
    pub fn new(position: Option<(f32, f32)>, values: Vec<f64>, raw_mean: f64) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sd =
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        Self {
            x: position.map(|p| p.0),
            y: position.map(|p| p.1),
            runs: values.len(),
            mean,
            sd,
            raw_mean,
            values,
        }
    }

    /// The robot's position, `None` for the no-robot baseline.
    pub fn position(&self) -> Option<(f32, f32)> {
        self.x.zip(self.y)
    }

    /// The rows of a whole map as `sim hri-map` writes it: [`Self::HEADER`], then one row per
    /// line (`#` lines are comments). The error says which line is wrong.
    pub fn parse_map(text: &str) -> Result<Vec<HriRow>, String> {
        let mut reader = csv::ReaderBuilder::new()
            .comment(Some(b'#'))
            .from_reader(text.as_bytes());
        let header = reader.headers().map_err(|e| e.to_string())?.clone();
        if header.iter().ne(Self::HEADER) {
            return Err(format!(
                "the header is {:?}, not `sim hri-map`'s {:?}",
                header.iter().collect::<Vec<_>>(),
                Self::HEADER.join(",")
            ));
        }
        reader
            .deserialize::<HriRow>()
            .enumerate()
            .map(|(n, row)| row.map_err(|e| format!("row {}: {e}", n + 2)))
            .collect()
    }

    /// The value of `key` in the text of a map's `meta.txt`, which `sim hri-map` writes beside
    /// `map.csv` as one `key value` line per setting (`seconds 400`, `calibration closed-v2`).
    pub fn meta_value<'a>(meta: &'a str, key: &str) -> Option<&'a str> {
        meta.lines().find_map(|line| {
            line.strip_prefix(key)
                .and_then(|rest| rest.strip_prefix(' '))
                .map(str::trim)
        })
    }
}

fn coordinate<S: Serializer>(v: &Option<f32>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => s.collect_str(v),
        None => s.serialize_str("none"),
    }
}

fn parse_coordinate<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f32>, D::Error> {
    let text = String::deserialize(d)?;
    match text.trim() {
        "none" => Ok(None),
        t => t.parse().map(Some).map_err(serde::de::Error::custom),
    }
}

fn decimals<const N: usize, S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(&format_args!("{v:.N$}"))
}

fn run_values<S: Serializer>(values: &[f64], s: S) -> Result<S::Ok, S::Error> {
    let text: Vec<String> = values.iter().map(|v| format!("{v:.2}")).collect();
    s.serialize_str(&text.join(";"))
}

fn parse_run_values<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let text = String::deserialize(d)?;
    text.split(';')
        .map(|v| v.trim().parse().map_err(serde::de::Error::custom))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_meta_value_is_found_by_its_whole_key() {
        let meta = "calibration closed-v2\nseconds 400\nseconds_total 9\nruns 5 \n";
        assert_eq!(HriRow::meta_value(meta, "seconds"), Some("400"));
        assert_eq!(HriRow::meta_value(meta, "runs"), Some("5"));
        assert_eq!(HriRow::meta_value(meta, "calibration"), Some("closed-v2"));
        assert_eq!(HriRow::meta_value(meta, "ratio"), None);
        assert_eq!(HriRow::meta_value("secondsx 3\n", "seconds"), None);
    }
}
