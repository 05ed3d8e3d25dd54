fn main() {
    eprintln!("gril-pilot: CLI in progress");
}
