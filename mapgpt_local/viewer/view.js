// Sorting and filtering of the episode table; everything else is static HTML.
(function () {
  const table = document.getElementById("episodes");
  const body = table.tBodies[0];
  const rows = Array.from(body.rows);
  const count = document.getElementById("count");
  const filters = {
    success: document.getElementById("f-success"),
    backtrack: document.getElementById("f-backtrack"),
    parse: document.getElementById("f-parse"),
    text: document.getElementById("f-text"),
  };
  function apply() {
    let shown = 0;
    const text = filters.text.value.trim().toLowerCase();
    for (const row of rows) {
      const ok = (!filters.success.value || row.dataset.success === filters.success.value) &&
        (!filters.backtrack.checked || row.dataset.backtrack === "1") &&
        (!filters.parse.checked || Number(row.dataset.parse) > 0) &&
        (!text || row.textContent.toLowerCase().includes(text));
      row.style.display = ok ? "" : "none";
      const article = document.getElementById("ep-" + row.dataset.id.replace(/[^A-Za-z0-9]/g, "-"));
      if (article) article.style.display = ok ? "" : "none";
      if (ok) shown += 1;
    }
    count.textContent = shown + " of " + rows.length + " episodes";
  }
  for (const el of Object.values(filters)) el.addEventListener("input", apply);
  Array.from(table.tHead.rows[0].cells).forEach(function (th, column) {
    th.addEventListener("click", function () {
      const ascending = !th.classList.contains("sorted-asc");
      for (const other of table.tHead.rows[0].cells) other.classList.remove("sorted-asc", "sorted-desc");
      th.classList.add(ascending ? "sorted-asc" : "sorted-desc");
      const key = function (row) {
        const cell = row.cells[column];
        return cell.dataset.v !== undefined ? Number(cell.dataset.v) : cell.textContent;
      };
      rows.sort(function (a, b) {
        const x = key(a), y = key(b);
        return (x < y ? -1 : x > y ? 1 : 0) * (ascending ? 1 : -1);
      });
      for (const row of rows) body.appendChild(row);
    });
  });
  apply();
  document.body.dataset.ready = "1";
})();
