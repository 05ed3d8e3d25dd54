fn main() {
    eprintln!("gril-sim: CLI in progress");
}
