// Sortable tables of the fblin_gym leaderboard site (no library, no network).
// Click a header of a table.sortable to sort its rows by that column; click again to
// reverse.  A cell sorts by its number when its first word is one ("=2", "-64.4 ± 0.3",
// "200k steps"), otherwise by its text; empty cells ("—", "n/a") go last either way.
"use strict";

(function () {
  var NUMBER = /^=?([-\u2212]?\d+(?:\.\d+)?(?:e[-+\u2212]?\d+)?)([kM]?)$/i;
  var EMPTY = /^(|—|-|n\/a)$/;

  function key(cell) {
    var text = (cell.getAttribute("data-sort") || cell.textContent).trim();
    if (EMPTY.test(text)) return null;
    var m = NUMBER.exec(text.split(/\s+/)[0]);
    if (m) {
      var x = parseFloat(m[1].replace("\u2212", "-"));
      if (m[2] === "k") x *= 1e3;
      if (m[2] === "M") x *= 1e6;
      return x;
    }
    return text.toLowerCase();
  }

  function compare(a, b) {
    if (typeof a === typeof b) return a < b ? -1 : a > b ? 1 : 0;
    return typeof a === "number" ? -1 : 1; // numbers before words
  }

  function sortBy(table, col, header) {
    var body = table.tBodies[0];
    if (!body) return;
    var descending = header.getAttribute("aria-sort") === "ascending";
    var rows = Array.prototype.slice.call(body.rows).map(function (row, i) {
      return {row: row, i: i, k: row.cells[col] ? key(row.cells[col]) : null};
    });
    rows.sort(function (a, b) {
      if (a.k === null || b.k === null) {
        return (a.k === null) - (b.k === null) || a.i - b.i;
      }
      return (descending ? -compare(a.k, b.k) : compare(a.k, b.k)) || a.i - b.i;
    });
    rows.forEach(function (r) { body.appendChild(r.row); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th) {
      th.removeAttribute("aria-sort");
    });
    header.setAttribute("aria-sort", descending ? "descending" : "ascending");
  }

  function init() {
    document.querySelectorAll("table.sortable").forEach(function (table) {
      if (!table.tHead) return;
      Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, col) {
        th.tabIndex = 0;
        th.title = "sort by this column";
        th.addEventListener("click", function () { sortBy(table, col, th); });
        th.addEventListener("keydown", function (ev) {
          if (ev.key === "Enter" || ev.key === " ") {
            ev.preventDefault();
            sortBy(table, col, th);
          }
        });
      });
    });
  }

  if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", init);
  } else {
    init();
  }
})();
