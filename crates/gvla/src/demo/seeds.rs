//! `gvla demo --seeds N`: the whole loop for N master seeds (each regenerates both regions
//! and retrains every model), then one table of the seed means.
//!
//! **Intervals.** Each seed's own report carries scene-level bootstrap intervals (data
//! uncertainty for that seed's models). Across seeds, the interval is the Student-t 95 %
//! interval of the mean of the N seed values, mean ± t_{0.975, N−1}·s/√N: it covers the
//! training randomness and the scene draw together, which a single seed's bootstrap cannot.

use anyhow::{Context as _, Result};
use gvla_data::write_atomic;
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Two-sided 95 % Student-t quantiles for 1..=10 degrees of freedom.
const T975: [f64; 10] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
];

/// Mean over seeds, its 95 % interval and every seed's value.
#[derive(Debug, Clone, Serialize)]
pub struct Across {
    pub mean: f64,
    pub ci: Option<[f64; 2]>,
    pub values: Vec<f64>,
}

fn across(values: Vec<f64>) -> Option<Across> {
    let v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let ci = (v.len() >= 2).then(|| {
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let t = T975[(v.len() - 2).min(T975.len() - 1)];
        let h = t * (var / n).sqrt();
        [mean - h, mean + h]
    });
    Some(Across {
        mean,
        ci,
        values: v,
    })
}

/// The quantities compared across seeds, for one Table I row.
const ROW_FIELDS: [(&str, &str); 8] = [
    ("ade_mean", "/ade_mean"),
    ("ade_mean_rel", "/ade_mean_rel"),
    ("ade90_mean_rel", "/ade90_mean_rel"),
    ("gap_captured", "/gap_captured"),
    ("activation", "/activation"),
    ("latency_mean_ms", "/latency_mean_ms"),
    ("test_auroc", "/router/test_auroc"),
    ("test_auprc", "/router/test_auprc"),
];

#[derive(Debug, Serialize)]
struct Row {
    key: String,
    name: String,
    fields: Vec<(String, Across)>,
}

fn num(v: &Value, ptr: &str) -> f64 {
    v.pointer(ptr).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

/// Per-region policy comparisons: π_s against π_b (population, long tail) and constant
/// velocity on the long tail.
fn region_fields(m: &Value, region: &str) -> Vec<(String, f64)> {
    let Some(r) = m["regions"]
        .as_array()
        .and_then(|a| a.iter().find(|r| r["region"] == region))
    else {
        return Vec::new();
    };
    let rel = |sub: &str, who: &str| {
        let b = num(r, &format!("/{sub}/base/mean"));
        (num(r, &format!("/{sub}/{who}/mean")) - b) / b
    };
    vec![
        (
            format!("{region} π_s population rel"),
            rel("population", "slow"),
        ),
        (
            format!("{region} π_s long-tail rel"),
            rel("long_tail", "slow"),
        ),
        (
            format!("{region} long-tail π_s − CV (m)"),
            num(r, "/long_tail/slow/mean") - num(r, "/long_tail/constant_velocity/mean"),
        ),
        (
            format!("{region} slow parse rate"),
            num(r, "/slow_parse_rate"),
        ),
    ]
}

fn read_metrics(dirs: &[PathBuf]) -> Result<Vec<Value>> {
    dirs.iter()
        .map(|d| {
            let p = d.join("metrics.json");
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", p.display()))
        })
        .collect()
}

fn rows_of(ms: &[Value]) -> Vec<Row> {
    let Some(first) = ms.first().and_then(|m| m["eval"]["strategies"].as_array()) else {
        return Vec::new();
    };
    first
        .iter()
        .map(|s0| {
            let key = s0["key"].as_str().unwrap_or_default().to_string();
            let pick = |m: &Value| {
                m["eval"]["strategies"]
                    .as_array()
                    .and_then(|a| a.iter().find(|s| s["key"] == key.as_str()))
                    .cloned()
                    .unwrap_or(Value::Null)
            };
            let fields = ROW_FIELDS
                .iter()
                .filter_map(|(name, ptr)| {
                    across(ms.iter().map(|m| num(&pick(m), ptr)).collect())
                        .map(|a| (name.to_string(), a))
                })
                .collect();
            Row {
                name: s0["name"].as_str().unwrap_or_default().to_string(),
                key,
                fields,
            }
        })
        .collect()
}

fn cell(a: Option<&Across>, pct: bool, seeds: usize) -> String {
    let Some(a) = a else {
        return "–".into();
    };
    let k = if pct { 100.0 } else { 1.0 };
    let f = |x: f64| {
        if pct {
            format!("{:+.1}", x * k)
        } else {
            format!("{x:.3}")
        }
    };
    let cell = match a.ci {
        Some([lo, hi]) => format!(
            "{}{} [{}, {}]",
            f(a.mean),
            if pct { "%" } else { "" },
            f(lo),
            f(hi)
        ),
        None => f(a.mean),
    };
    if a.values.len() < seeds {
        format!("{cell} ({} of {seeds} seeds)", a.values.len())
    } else {
        cell
    }
}

fn markdown(seeds: &[u64], rows: &[Row], extra: &[(String, Across)]) -> String {
    let mut s = format!(
        "# Table I across seeds {seeds:?} (withheld region `de`, test split)\n\n\
         Mean over {} seeds; [lo, hi] = Student-t 95 % interval of that mean (each seed \
         regenerates both regions and retrains every model). Per-seed reports with \
         scene-level bootstrap intervals: `seed-S/report.md`. A cell whose quantity is \
         undefined in some seeds (gap captured, where the oracle is not better than π_b) \
         averages the seeds where it is defined and says how many.\n\n\
         | strategy | ADE mean (m) | Δ ADE mean | Δ ADE_90 mean | gap captured | activation | AUROC | AUPRC |\n\
         |---|---|---|---|---|---|---|---|\n",
        seeds.len()
    );
    for r in rows {
        let g = |n: &str| r.fields.iter().find(|f| f.0 == n).map(|f| &f.1);
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.name,
            cell(g("ade_mean"), false, seeds.len()),
            cell(g("ade_mean_rel"), true, seeds.len()),
            cell(g("ade90_mean_rel"), true, seeds.len()),
            cell(g("gap_captured"), true, seeds.len()),
            cell(g("activation"), true, seeds.len()).replace('+', ""),
            cell(g("test_auroc"), false, seeds.len()),
            cell(g("test_auprc"), false, seeds.len()),
        );
    }
    s += "\n| quantity | mean [95 % interval] | per seed |\n|---|---|---|\n";
    for (name, a) in extra {
        let pct = !name.contains("(m)");
        let vals: Vec<String> = a
            .values
            .iter()
            .map(|v| {
                if pct {
                    format!("{:.1}%", 100.0 * v)
                } else {
                    format!("{v:.3}")
                }
            })
            .collect();
        s += &format!(
            "| {name} | {} | {} |\n",
            cell(Some(a), pct, seeds.len()),
            vals.join(", ")
        );
    }
    s
}

/// Aggregates finished seed runs under `out/seed-S/` into `out/seeds.md` and `out/seeds.json`.
pub fn aggregate(out: &Path, seeds: &[u64]) -> Result<String> {
    let dirs: Vec<PathBuf> = seeds.iter().map(|s| seed_dir(out, *s)).collect();
    let ms = read_metrics(&dirs)?;
    let rows = rows_of(&ms);
    let mut extra: Vec<(String, Across)> = Vec::new();
    for ptr in ["/eval/long_tail_share", "/eval/slow_parse_rate"] {
        if let Some(a) = across(ms.iter().map(|m| num(m, ptr)).collect()) {
            extra.push((format!("de test {}", &ptr[6..]), a));
        }
    }
    for region in ["us_val", "de"] {
        let per: Vec<Vec<(String, f64)>> = ms.iter().map(|m| region_fields(m, region)).collect();
        for (i, (name, _)) in per
            .first()
            .cloned()
            .unwrap_or_default()
            .into_iter()
            .enumerate()
        {
            if let Some(a) = across(per.iter().filter_map(|p| p.get(i).map(|x| x.1)).collect()) {
                extra.push((name, a));
            }
        }
    }
    let md = markdown(seeds, &rows, &extra);
    write_atomic(&out.join("seeds.md"), md.as_bytes())?;
    let json = serde_json::json!({ "seeds": seeds, "strategies": rows, "quantities": extra });
    write_atomic(&out.join("seeds.json"), &serde_json::to_vec_pretty(&json)?)?;
    Ok(md)
}

/// Where seed `s` of a multi-seed run lives.
pub fn seed_dir(out: &Path, s: u64) -> PathBuf {
    out.join(format!("seed-{s}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_interval_by_hand() {
        let a = across(vec![1.0, 2.0, 3.0]).unwrap();
        // mean 2, s = 1, t(2) = 4.303: 2 ± 4.303/√3.
        let h = 4.303 / 3f64.sqrt();
        let ci = a.ci.unwrap();
        assert!((a.mean - 2.0).abs() < 1e-12);
        assert!((ci[0] - (2.0 - h)).abs() < 1e-9 && (ci[1] - (2.0 + h)).abs() < 1e-9);
        assert!(across(vec![f64::NAN]).is_none());
        assert!(across(vec![5.0]).unwrap().ci.is_none());
    }
}
