//! Times retrieval queries against a database of 10^4 entries (random features, the default
//! model's widths): `cargo run --release --example retrieval_bench`. Prints the median of 200.
use candle_core::{Device, Tensor};
use sight::retrieval::{Database, DbIndex, DbMesh, Entry};
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let n = 10_000;
    let dev = Device::Cpu;
    let real = Database::open(std::path::Path::new("models/default/db"))?;
    let (di, dt) = (real.image.dim(1)?, real.text.dim(1)?);
    let entries: Vec<Entry> = (0..n)
        .map(|i| Entry {
            sequence: format!("s{i}"),
            task: "pour kettle".into(),
            category: "kettle".into(),
            instance: format!("k{}", i % 100),
        })
        .collect();
    let meshes: BTreeMap<String, DbMesh> = (0..100)
        .map(|i| {
            (
                format!("k{i}"),
                DbMesh {
                    category: "kettle".into(),
                    parts: vec![],
                    hinge: None,
                    grids: String::new(),
                },
            )
        })
        .collect();
    let index = DbIndex {
        entries,
        meshes,
        ..real.index.clone()
    };
    let image = Tensor::randn(0f32, 1.0, (n, di), &dev)?;
    let norm = |t: &Tensor| -> anyhow::Result<Tensor> {
        Ok(t.broadcast_div(&t.sqr()?.sum_keepdim(1)?.sqrt()?)?)
    };
    let db = Database::from_parts(
        real.root.clone(),
        index,
        norm(&image)?,
        image.mean_keepdim(0)?,
        norm(&Tensor::randn(0f32, 1.0, (n, dt), &dev)?)?,
    );
    let mut times = Vec::new();
    for i in 0..200 {
        let q = Tensor::randn(0f32, 1.0, di, &dev)?;
        let t = Tensor::randn(0f32, 1.0, dt, &dev)?;
        let start = std::time::Instant::now();
        let hit = db.query(&q, &t)?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
        if i == 0 {
            println!("first hit: row {}", hit.row);
        }
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{n} entries: median query {:.2} ms, p95 {:.2} ms (features only, no encoding)",
        times[100], times[190]
    );
    Ok(())
}
